//! Every scripted skill succeeds on at least 95 % of random feasible resets, and at least 85 %
//! of the resets can be planned. One check, [`check_all_skills`], at two sizes: [`CI_RESETS`]
//! per task in the default suite (what `cargo test --workspace` and CI run; about 25 s in the
//! debug test profile on 2 shared cores) and [`FULL_RESETS`] in the ignored full check (about
//! 90 s), run with `cargo test -p disco-sim --test integration skills -- --include-ignored`.
//!
//! "Feasible" means the task's own feasibility check holds (guaranteed by `sample_reset`) and
//! the skill can be planned (its approach is not blocked by another block); the test also
//! bounds how often planning is refused, so the bar cannot be met by refusing hard resets.

use disco_sim::env::PlayTable;
use disco_sim::reset::{rng_for, sample_reset};
use disco_sim::skills::{plan, Extent};
use disco_sim::task::Task;

fn success_rate(task: Task, resets: u64) -> (u32, u32) {
    let (mut ok, mut planned) = (0, 0);
    for ep in 0..resets {
        let mut rng = rng_for(2024, ep);
        let reset = sample_reset(Some(task), &mut rng);
        let mut env = PlayTable::new(&reset);
        let start = env.snapshot();
        let Some(mut script) = plan(task, &start, Extent::Complete, &mut rng) else {
            continue;
        };
        planned += 1;
        let mut success = false;
        while let Some(a) = script.act(env.target(), &env.proprio(), &mut rng) {
            env.step(&a).unwrap();
            success |= task.success(&start, &env.snapshot());
        }
        ok += success as u32;
    }
    (ok, planned)
}

/// Resets per task in the default suite: sized to run in about 30 s in the debug test profile.
const CI_RESETS: u64 = 60;
/// Resets per task in the full check the README quotes (ignored by default).
const FULL_RESETS: u64 = 200;
/// The least fraction of a task's resets its skill must be able to plan.
const MIN_PLANNED: f64 = 0.85;
/// The least fraction of the planned attempts that must succeed.
const MIN_SUCCESS: f64 = 0.95;

#[test]
fn every_skill_succeeds_on_95_percent_of_60_feasible_resets() {
    check_all_skills(CI_RESETS);
}

#[test]
#[ignore = "the full 200-reset check: about 90 s in the debug profile; run with --include-ignored"]
fn every_skill_succeeds_on_95_percent_of_200_feasible_resets() {
    check_all_skills(FULL_RESETS);
}

/// Runs every task's skill from `resets` resets (the first `resets` of seed 2024, so a larger
/// count extends a smaller one) and asserts the bars: at least [`MIN_PLANNED`] of the resets
/// plannable, at least [`MIN_SUCCESS`] of the planned ones successful.
fn check_all_skills(resets: u64) {
    // Two threads: the test machine has two cores.
    let results: Vec<(Task, (u32, u32))> = std::thread::scope(|s| {
        let halves: Vec<_> = Task::ALL
            .chunks(Task::ALL.len().div_ceil(2))
            .map(|tasks| {
                s.spawn(move || {
                    tasks
                        .iter()
                        .map(|&t| (t, success_rate(t, resets)))
                        .collect::<Vec<_>>()
                })
            })
            .collect();
        halves.into_iter().flat_map(|h| h.join().unwrap()).collect()
    });
    let mut report = String::new();
    for (task, (ok, planned)) in &results {
        report += &format!("{task}: {ok}/{planned}\n");
    }
    for (task, (ok, planned)) in &results {
        assert!(
            *planned as f64 >= MIN_PLANNED * resets as f64,
            "{task}: only {planned}/{resets} resets plannable\n{report}"
        );
        assert!(
            *ok as f64 >= MIN_SUCCESS * *planned as f64,
            "{task}: {ok}/{planned} succeeded\n{report}"
        );
    }
}

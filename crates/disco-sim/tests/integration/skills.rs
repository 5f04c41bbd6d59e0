//! Every scripted skill succeeds on at least 95 % of random feasible resets: 60 per task in
//! the default suite (CI's budget), 200 in the ignored full check
//! (`cargo test -p disco-sim --test skills -- --ignored`).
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

#[test]
fn every_skill_succeeds_on_95_percent_of_60_feasible_resets() {
    check_all_skills(60);
}

#[test]
#[ignore = "the full 200-reset check takes about a minute; run with --ignored"]
fn every_skill_succeeds_on_95_percent_of_200_feasible_resets() {
    check_all_skills(200);
}

/// Runs every task's skill from `resets` resets and asserts the bars: at least 85 % of the
/// resets plannable, at least 95 % of the planned ones successful.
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
            *planned as f64 >= 0.85 * resets as f64,
            "{task}: only {planned}/{resets} resets plannable\n{report}"
        );
        assert!(
            *ok as f64 >= 0.95 * *planned as f64,
            "{task}: {ok}/{planned} succeeded\n{report}"
        );
    }
}

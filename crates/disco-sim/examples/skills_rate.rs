//! Per-skill success rates over N random resets: `cargo run --release -p disco-sim --example skills_rate [N] [task]` (VERBOSE=1 prints failing episodes).
use disco_sim::env::PlayTable;
use disco_sim::reset::{rng_for, sample_reset};
use disco_sim::skills::{plan, Extent};
use disco_sim::task::Task;

fn main() {
    let n: u64 = std::env::args()
        .nth(1)
        .map(|s| s.parse().unwrap())
        .unwrap_or(50);
    let only = std::env::args().nth(2);
    let t0 = std::time::Instant::now();
    let mut total_steps = 0u64;
    for task in Task::ALL {
        if let Some(o) = &only {
            if task.name() != o {
                continue;
            }
        }
        let (mut ok, mut tried, mut skipped) = (0, 0, 0);
        let mut fails = vec![];
        for ep in 0..n {
            let mut rng = rng_for(7, ep);
            let reset = sample_reset(Some(task), &mut rng);
            let mut env = PlayTable::new(&reset);
            let start = env.snapshot();
            let Some(mut script) = plan(task, &start, Extent::Complete, &mut rng) else {
                skipped += 1;
                continue;
            };
            tried += 1;
            let mut success = false;
            while let Some(a) = script.act(env.target(), &env.proprio(), &mut rng) {
                env.step(&a).unwrap();
                total_steps += 1;
                if task.success(&start, &env.snapshot()) {
                    success = true;
                }
            }
            if success {
                ok += 1
            } else {
                fails.push(ep);
                if std::env::var("VERBOSE").is_ok() {
                    let e = env.snapshot();
                    let b = task.block();
                    println!(
                        "  ep {ep}: start {:?} end {:?} contacts {:?} -> {:?}",
                        b.map(|b| (start.scene.block_pos(b), start.scene.block_euler(b))),
                        b.map(|b| (e.scene.block_pos(b), e.scene.block_euler(b))),
                        b.map(|b| start.contacts[b.index()]),
                        b.map(|b| e.contacts[b.index()])
                    );
                }
            }
        }
        println!(
            "{:18} {ok}/{tried} ({skipped} not plannable) fails {:?}",
            task.name(),
            &fails[..fails.len().min(8)]
        );
    }
    println!("{total_steps} steps in {:?}", t0.elapsed());
}

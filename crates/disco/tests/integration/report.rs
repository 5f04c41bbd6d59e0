//! `disco report`: aggregation over seeds, the markdown tables, the charts, and the errors
//! on inputs that cannot make a report (duplicate seeds, files that are not cells).

use std::path::{Path, PathBuf};

use disco::eval::{EvalCell, CELL_FORMAT};
use disco::report::{chart_size, run_report, Report, ReportSpec, DEFAULT_KEEP};
use disco::rollout::{CellSummary, EpisodeOutcome, FirstEvent, PolicyTiming, StopReason};
use disco_sim::{Event, Task};

const EPISODES: usize = 10;

/// A cell of `EPISODES` synthetic episodes: the first `strict` succeed, the first `target`
/// moved the task's own object first, the rest moved another object (nothing, for the last).
fn cell(label: &str, task: &str, seed: u64, strict: usize, target: usize) -> EvalCell {
    let t: Task = task.parse().unwrap();
    let other = if t.event() == Event::DoorLeft {
        Event::DrawerOpen
    } else {
        Event::DoorLeft
    };
    let outcomes: Vec<EpisodeOutcome> = (0..EPISODES)
        .map(|k| {
            let event = if k < target {
                Some(t.event())
            } else {
                (k + 1 < EPISODES).then_some(other)
            };
            EpisodeOutcome {
                episode: k as u64,
                success: k < strict,
                steps_to_success: (k < strict).then_some(40 + k),
                first_event: event.map(|event| FirstEvent {
                    event: event.name().into(),
                    step: 12,
                }),
                target_first: k < target,
                steps: 60,
                stop: StopReason::EarlyStop,
            }
        })
        .collect();
    EvalCell {
        format: CELL_FORMAT.to_string(),
        label: label.to_string(),
        policy: PathBuf::from(format!("runs/{label}/checkpoints/step-1000.json")),
        policy_step: 1000,
        policy_digest: None,
        task: task.to_string(),
        early_stop: "first-motion".to_string(),
        seed,
        horizon: 400,
        executed_steps: 8,
        summary: CellSummary::from_outcomes(&outcomes),
        outcomes,
        wall_s: 1.5,
        machine: "test-machine".to_string(),
        command: format!("disco eval --label {label}"),
        git_revision: Some("abc123".to_string()),
        guidance: None,
        guidance_stats: None,
        // The steered policy costs 4× the base per chunk.
        policy_timing: Some(PolicyTiming {
            calls: 10,
            chunks: 100,
            policy_s: if label == "base" { 0.5 } else { 2.0 },
        }),
        chunk_ranking: None,
        shown: None,
        goal_guidance: None,
        weights: Default::default(),
    }
}

fn write(dir: &Path, name: &str, cell: &EvalCell) -> PathBuf {
    let path = dir.join(name);
    std::fs::write(&path, serde_json::to_vec_pretty(cell).unwrap()).unwrap();
    path
}

fn args(inputs: Vec<PathBuf>, out: PathBuf) -> ReportSpec {
    ReportSpec {
        inputs,
        out,
        title: Some("Test sweep".into()),
        headline: vec![
            "base:first-motion:strict".parse().unwrap(),
            "steered:first-motion:target-first".parse().unwrap(),
        ],
        reference: None,
        keep: DEFAULT_KEEP,
    }
}

/// Two labels × two seeds on drawer_open, plus one seed of door_left for `base`.
fn sweep(dir: &Path) {
    let base = dir.join("base");
    let steered = dir.join("steered/nested");
    std::fs::create_dir_all(&base).unwrap();
    std::fs::create_dir_all(&steered).unwrap();
    write(
        &base,
        "drawer_open__first-motion__seed0.json",
        &cell("base", "drawer_open", 0, 2, 3),
    );
    write(
        &base,
        "drawer_open__first-motion__seed1.json",
        &cell("base", "drawer_open", 1, 4, 5),
    );
    write(
        &base,
        "door_left__first-motion__seed0.json",
        &cell("base", "door_left", 0, 7, 7),
    );
    write(
        &steered,
        "drawer_open__first-motion__seed0.json",
        &cell("steered", "drawer_open", 0, 6, 8),
    );
    write(
        &steered,
        "drawer_open__first-motion__seed1.json",
        &cell("steered", "drawer_open", 1, 6, 6),
    );
    std::fs::write(dir.join("notes.txt"), "not json, ignored").unwrap();
}

fn report_of(dir: &Path) -> Report {
    run_report(&args(
        vec![dir.join("base"), dir.join("steered")],
        dir.join("report"),
    ))
    .unwrap()
}

fn close(a: f64, b: f64) -> bool {
    (a - b).abs() < 1e-9
}

#[test]
fn means_and_sample_stds_over_seeds() {
    let dir = tempfile::tempdir().unwrap();
    sweep(dir.path());
    let report = report_of(dir.path());
    let keys: Vec<(&str, &str)> = report
        .rows
        .iter()
        .map(|r| (r.label.as_str(), r.task.as_str()))
        .collect();
    assert_eq!(
        keys,
        [
            ("base", "door_left"),
            ("base", "drawer_open"),
            ("steered", "drawer_open")
        ]
    );

    let base = &report.rows[1];
    assert_eq!(base.seeds, [0, 1]);
    assert_eq!(base.episodes, [EPISODES, EPISODES]);
    assert_eq!(base.strict_per_seed, [0.2, 0.4]);
    assert!(
        close(base.strict.mean, 0.3) && close(base.strict.std, 0.02f64.sqrt()),
        "{:?}",
        base.strict
    );
    assert!(close(base.target_first.mean, 0.4) && close(base.target_first.std, 0.02f64.sqrt()));
    // First events: drawer_open 0.3/0.5, door_left 0.6/0.4, none 0.1 each.
    assert!(
        close(base.first_events["drawer_open"], 0.4) && close(base.first_events["door_left"], 0.5)
    );
    assert!(close(base.first_events["none"], 0.1));

    let steered = &report.rows[2];
    assert!(close(steered.strict.mean, 0.6) && close(steered.strict.std, 0.0));
    assert!(
        close(steered.target_first.mean, 0.7) && close(steered.target_first.std, 0.02f64.sqrt())
    );
    assert_eq!(report.rows[0].seeds, [0], "one seed");
    assert_eq!(report.rows[0].strict.std, 0.0);
}

#[test]
fn markdown_has_the_tables_footnote_and_provenance() {
    let dir = tempfile::tempdir().unwrap();
    sweep(dir.path());
    let report = report_of(dir.path());
    let md = std::fs::read_to_string(&report.markdown).unwrap();
    assert!(md.starts_with("# Test sweep\n"), "{md}");
    assert!(md.contains("## Early stop: first-motion"), "{md}");
    assert!(
        md.contains(
            "| task | base strict (first-motion) | steered target-first (first-motion) |\n|---|---|---|\n\
             | door_left | 0.700 (1) | — |\n\
             | drawer_open | 0.300 ± 0.141 (2) | 0.700 ± 0.141 (2) |\n"
        ),
        "summary table: {md}"
    );
    assert!(md.find("## Summary") < md.find("## Early stop"), "{md}");
    assert!(md.contains("| task | base | steered |"), "{md}");
    assert!(
        md.contains("| drawer_open | 0.300 ± 0.141 | 0.600 ± 0.000 |"),
        "{md}"
    );
    assert!(
        md.contains("| drawer_open | 0.400 ± 0.141 | 0.700 ± 0.141 |"),
        "target-first table: {md}"
    );
    assert!(md.contains("| door_left | 0.700 | — |"), "{md}");
    assert!(
        md.contains(
            "cells differ: 1 seed × 10 episodes; 2 seeds × 10 episodes; early stop: first-motion"
        ),
        "{md}"
    );
    assert!(
        md.contains("![Strict success (first-motion)](strict_first-motion.png)"),
        "{md}"
    );
    assert!(md.contains("### First events: base (first-motion)"), "{md}");
    assert!(
        md.contains("| task | door_left | drawer_open | none |"),
        "{md}"
    );
    assert!(
        md.contains("| drawer_open | 0.500 | 0.400 | 0.100 |"),
        "{md}"
    );
    assert!(md.contains("## Deployment cost"), "{md}");
    assert!(
        md.contains("| 10.0 | 50.0 | 5.00 | 1.00 |"),
        "base cost: {md}"
    );
    assert!(
        md.contains("| 10.0 | 200.0 | 20.00 | 4.00 |"),
        "steered cost: {md}"
    );
    assert!(
        md.contains("disco eval --label base\ndisco eval --label steered\n"),
        "{md}"
    );
    assert!(
        md.contains("- test-machine\n") && md.contains("- abc123\n"),
        "{md}"
    );
}

#[test]
fn a_reference_label_gives_every_other_label_its_share_and_the_bar() {
    let dir = tempfile::tempdir().unwrap();
    sweep(dir.path());
    let inputs = vec![dir.path().join("base"), dir.path().join("steered")];
    let share = |reference: &str, keep: f64| {
        let mut a = args(inputs.clone(), dir.path().join("report"));
        a.reference = Some(reference.into());
        a.keep = keep;
        let report = run_report(&a).unwrap();
        std::fs::read_to_string(&report.markdown).unwrap()
    };
    // base keeps 0.3 of steered's 0.6 on drawer_open, steered's only task.
    let md = share("steered", DEFAULT_KEEP);
    assert!(
        md.contains(
            "### Strict success as a share of steered's\n\n\
             Means over seeds; a label keeps the bar when its mean is at least 80 % of \
             steered's on every task steered was evaluated on.\n\n\
             | label | drawer_open | ≥ 80 % on every task |\n|---|---|---|\n\
             | base | 50 % | no |\n"
        ),
        "{md}"
    );
    assert!(share("steered", 0.5).contains(
        "| label | drawer_open | ≥ 50 % on every task |\n|---|---|---|\n| base | 50 % | yes |\n"
    ));
    // steered doubles base on drawer_open but was never evaluated on door_left.
    assert!(share("base", DEFAULT_KEEP).contains("| steered | — | 200 % | no |\n"));

    let mut a = args(inputs.clone(), dir.path().join("missing"));
    a.reference = Some("merged".into());
    let err = format!("{:#}", run_report(&a).unwrap_err());
    assert!(
        err.contains("--reference merged") && err.contains("labels: base, steered"),
        "{err}"
    );
    assert!(
        !dir.path().join("missing").exists(),
        "nothing written on bad input"
    );
    a.reference = Some("base".into());
    a.keep = 0.0;
    let err = format!("{:#}", run_report(&a).unwrap_err());
    assert!(err.contains("--keep 0"), "{err}");
}

#[test]
fn charts_are_pngs_of_the_configured_size() {
    let dir = tempfile::tempdir().unwrap();
    sweep(dir.path());
    let report = report_of(dir.path());
    let out = dir.path().join("report");
    assert_eq!(
        report.charts,
        [
            out.join("strict_first-motion.png"),
            out.join("target_first_first-motion.png")
        ]
    );
    for chart in &report.charts {
        let dec = png::Decoder::new(std::io::BufReader::new(std::fs::File::open(chart).unwrap()));
        let mut reader = dec.read_info().unwrap();
        let info = reader.info();
        assert_eq!(
            (info.width, info.height),
            chart_size(2),
            "{}",
            chart.display()
        );
        let mut buf = vec![0; reader.output_buffer_size().unwrap()];
        reader.next_frame(&mut buf).unwrap();
        assert!(buf.iter().any(|&b| b < 128), "{} is blank", chart.display());
    }
    let leftovers: Vec<_> = std::fs::read_dir(&out)
        .unwrap()
        .map(|e| e.unwrap().file_name())
        .filter(|n| n.to_string_lossy().ends_with(".tmp"))
        .collect();
    assert!(leftovers.is_empty(), "{leftovers:?}");
}

#[test]
fn duplicate_seed_names_both_files() {
    let dir = tempfile::tempdir().unwrap();
    let a = write(dir.path(), "a.json", &cell("base", "drawer_open", 3, 1, 1));
    let b = write(dir.path(), "b.json", &cell("base", "drawer_open", 3, 2, 2));
    let err = run_report(&args(
        vec![dir.path().to_path_buf()],
        dir.path().join("out"),
    ))
    .unwrap_err();
    let msg = format!("{err:#}");
    assert!(
        msg.contains(a.to_str().unwrap()) && msg.contains(b.to_str().unwrap()),
        "{msg}"
    );
    assert!(msg.contains("seed 3") && msg.lines().count() == 1, "{msg}");
    assert!(
        !dir.path().join("out").exists(),
        "nothing written on bad input"
    );
}

#[test]
fn the_same_file_twice_is_not_a_duplicate() {
    let dir = tempfile::tempdir().unwrap();
    let a = write(dir.path(), "a.json", &cell("base", "drawer_open", 0, 1, 1));
    let report = run_report(&args(
        vec![dir.path().to_path_buf(), a],
        dir.path().join("out"),
    ))
    .unwrap();
    assert_eq!(report.rows.len(), 1);
    assert_eq!(report.rows[0].seeds, [0]);
}

#[test]
fn bad_inputs_fail_in_one_line_naming_the_path() {
    let dir = tempfile::tempdir().unwrap();
    write(
        dir.path(),
        "good.json",
        &cell("base", "drawer_open", 0, 1, 1),
    );
    let other = dir.path().join("sub/config.json");
    std::fs::create_dir_all(other.parent().unwrap()).unwrap();
    std::fs::write(&other, r#"{"format": "something-else", "lr": 0.001}"#).unwrap();
    let out = dir.path().join("out");
    let cases = [
        (vec![dir.path().to_path_buf()], other.clone()),
        (vec![dir.path().join("missing")], dir.path().join("missing")),
    ];
    for (inputs, named) in cases {
        let msg = format!("{:#}", run_report(&args(inputs, out.clone())).unwrap_err());
        assert!(
            msg.contains(named.to_str().unwrap()) && msg.lines().count() == 1,
            "{msg}"
        );
    }
    let empty = dir.path().join("empty");
    std::fs::create_dir(&empty).unwrap();
    let msg = format!(
        "{:#}",
        run_report(&args(vec![empty.clone()], out.clone())).unwrap_err()
    );
    assert!(
        msg.contains("no evaluation cells") && msg.contains(empty.to_str().unwrap()),
        "{msg}"
    );
}

#[test]
fn forgetting_places_each_cell_by_its_ordering_and_averages_over_orderings() {
    use disco::report::{run_forgetting, ForgettingSpec, EARLIER, POOLED};

    let tmp = tempfile::tempdir().unwrap();
    let root = tmp.path().join("sequential/eval");
    // Two orderings of three tasks; strict successes out of EPISODES, the last task high.
    let orderings = [
        ("button_on+switch_on+drawer_close", 2000, [1, 2, 9]),
        ("drawer_close+button_on+switch_on", 2001, [3, 0, 8]),
    ];
    for (ordering, seed, strict) in orderings {
        let dir = root.join(ordering).join("unguided");
        std::fs::create_dir_all(&dir).unwrap();
        for (task, s) in ordering.split('+').zip(strict) {
            write(
                &dir,
                &format!("{task}.json"),
                &cell("sequential", task, seed, s, s / 2),
            );
        }
    }
    let out = tmp.path().join("report");
    let args = ForgettingSpec {
        inputs: vec![root.clone()],
        out: out.clone(),
        title: Some("Test run".into()),
    };
    let report = run_forgetting(&args).unwrap();
    let strict = |column: &str| {
        let r = report.rows.iter().find(|r| r.task == column).unwrap();
        (r.strict.mean, r.strict_per_seed.clone(), r.seeds.clone())
    };
    let close = |a: f64, b: f64| (a - b).abs() < 1e-9;
    let (m, per, seeds) = strict("1st");
    assert!(close(m, 0.2) && per.len() == 2, "{m} {per:?}");
    assert_eq!(seeds, [2000, 2001]);
    assert!(close(strict("2nd").0, 0.1));
    assert!(close(strict("3rd (last)").0, 0.85));
    let (m, per, _) = strict(EARLIER);
    assert!(close(m, 0.15) && close(per[0], 0.15) && close(per[1], 0.15));
    assert!(close(strict(POOLED).0, (0.4 + 11.0 / 30.0) / 2.0));
    let md = std::fs::read_to_string(&report.markdown).unwrap();
    assert!(md.contains("| 3rd (last) |"), "{md}");
    assert!(
        md.contains("| button_on → switch_on → drawer_close | 0.10 | **0.90** | 0.20 |"),
        "{md}"
    );
    // button_on came 1st in one ordering and 2nd in the other.
    assert!(
        md.contains("| button_on | 0.10 (1) | 0.00 (1) | — |"),
        "{md}"
    );
    // button_on came 1st in one ordering and 2nd in the other.
    assert!(
        md.contains("| button_on | 0.10 (1) | 0.00 (1) | — (0) |")
            || md.contains("| button_on | 0.10 (1) | 0.00 (1) | — |"),
        "{md}"
    );
    for chart in &report.charts {
        assert!(std::fs::read(chart).unwrap().starts_with(b"\x89PNG"));
    }

    // An ordering without one of its tasks' cells, and a cell outside an ordering's
    // directory, are refused by name.
    let lost = root.join("drawer_close+button_on+switch_on/unguided/switch_on.json");
    std::fs::remove_file(&lost).unwrap();
    let err = run_forgetting(&args).unwrap_err().to_string();
    assert!(
        err.contains("no cell of switch_on in ordering drawer_close+button_on+switch_on"),
        "{err}"
    );
    let stray = tmp.path().join("stray");
    std::fs::create_dir_all(&stray).unwrap();
    let file = write(
        &stray,
        "button_on.json",
        &cell("sequential", "button_on", 7, 1, 1),
    );
    let err = run_forgetting(&ForgettingSpec {
        inputs: vec![file],
        ..args
    })
    .unwrap_err()
    .to_string();
    assert!(err.contains("not in an ORDERING/MODE/ directory"), "{err}");
}

#[test]
fn shuffled_goal_cells_report_both_rates() {
    use disco::eval::{Shown, ShownOutcome, ShownRecord, ShownSuccess};
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("cells");
    std::fs::create_dir_all(&dir).unwrap();
    // Two seeds of drawer_open shown switch_on: 2 and 4 of 10 own successes; of the shown
    // task 3 of 5 and 1 of 4 feasible episodes.
    for (seed, strict, feasible, done) in [(0, 2, 5, 3), (1, 4, 4, 1)] {
        let mut c = cell("goal+shuffled-goal", "drawer_open", seed, strict, strict);
        let outcomes = (0..EPISODES)
            .map(|k| ShownOutcome {
                episode: k as u64,
                feasible: k < feasible,
                steps_to_success: (k < done).then_some(30),
            })
            .collect();
        c.shown = Some(ShownRecord {
            condition: Shown::Task(Task::SwitchOn),
            success: Some(ShownSuccess {
                feasible,
                successes: done,
                strict_success: done as f64 / feasible as f64,
                outcomes,
            }),
        });
        write(
            &dir,
            &format!("drawer_open__first-motion__seed{seed}__shown-switch_on.json"),
            &c,
        );
    }
    let report = run_report(&ReportSpec {
        headline: Vec::new(),
        ..args(vec![dir], tmp.path().join("report"))
    })
    .unwrap();
    let md = std::fs::read_to_string(&report.markdown).unwrap();
    let section = md
        .split("## Shown another task's condition")
        .nth(1)
        .expect("a shown section");
    // Own 0.2 and 0.4: 0.300 ± 0.141; shown 0.6 and 0.25: 0.425 ± 0.247; 9 feasible.
    let row = "| goal+shuffled-goal | first-motion | drawer_open | switch_on | 2 | 0.300 ± 0.141 | 0.425 ± 0.247 | 9 |";
    assert!(section.contains(row), "{section}");
}

//! End-to-end behaviour of the on-disk format: round trip, stats, errors, atomic writes,
//! sampling and goal examples over a written dataset.

use std::path::{Path, PathBuf};

use disco_data::{
    DataError, Dataset, DatasetSpec, DatasetWriter, EpisodeBuffer, EpisodeSplit, FeatureSpec,
    GoalExamples, SequenceSampler, WriteOptions, ACTION, INFO_PATH, OBS_ENV_STATE, OBS_STATE,
};

const LABELS: [&str; 3] = ["open_drawer", "push_block", "idle"];

fn spec() -> DatasetSpec {
    DatasetSpec::new(30)
        .with_robot_type("disco_panda")
        .with_feature(
            FeatureSpec::float32(OBS_STATE, 8).with_names((0..8).map(|i| format!("q{i}"))),
        )
        .with_feature(FeatureSpec::float32(OBS_ENV_STATE, 24))
        .with_feature(FeatureSpec::float32(ACTION, 7))
        .with_feature(FeatureSpec::int64("action_chunk_index", 1))
        .with_segment_labels(LABELS)
}

/// Deterministic awkward floats: sign changes, -0.0, subnormals, extremes, ordinary values.
fn value(seed: u64) -> f32 {
    let x = seed
        .wrapping_mul(6364136223846793005)
        .wrapping_add(1442695040888963407);
    match x % 11 {
        0 => -0.0,
        1 => f32::MIN_POSITIVE / 3.0,
        2 => f32::MAX,
        3 => -1.0e-30,
        _ => f32::from_bits(((x >> 33) as u32 & 0x807F_FFFF) | 0x3F00_0000), // +-[0.5, 1)
    }
}

/// Episode `e` of length `len`: segments of 7 frames cycling through the labels.
fn episode(spec: &DatasetSpec, e: usize, len: usize, task: &str) -> EpisodeBuffer {
    let mut b = EpisodeBuffer::new(spec, task);
    let mut state = [0f32; 8];
    let mut env = [0f32; 24];
    let mut act = [0f32; 7];
    for t in 0..len {
        if t % 7 == 0 {
            b.begin_segment(LABELS[(e + t / 7) % 3]).unwrap();
        }
        let base = (e * 10_000 + t * 100) as u64;
        state
            .iter_mut()
            .enumerate()
            .for_each(|(i, v)| *v = value(base + i as u64));
        env.iter_mut()
            .enumerate()
            .for_each(|(i, v)| *v = value(base + 10 + i as u64));
        act.iter_mut()
            .enumerate()
            .for_each(|(i, v)| *v = value(base + 50 + i as u64));
        b.push_frame_with(&[&state, &env, &act], &[&[(t / 8) as i64]])
            .unwrap();
    }
    b
}

fn write(dir: &Path, lens: &[usize]) -> Vec<EpisodeBuffer> {
    let spec = spec();
    let mut w = DatasetWriter::create(dir, spec.clone()).unwrap();
    let eps: Vec<EpisodeBuffer> = lens
        .iter()
        .enumerate()
        .map(|(e, &n)| {
            episode(
                &spec,
                e,
                n,
                if e % 2 == 0 {
                    "play"
                } else {
                    "open the drawer"
                },
            )
        })
        .collect();
    for ep in &eps {
        w.add_episode(ep).unwrap();
    }
    let s = w.finish().unwrap();
    assert_eq!(s.total_frames, lens.iter().sum::<usize>());
    eps
}

fn bits(v: &[f32]) -> Vec<u32> {
    v.iter().map(|x| x.to_bits()).collect()
}

#[test]
fn round_trip_is_bit_for_bit() {
    let root = tempfile::tempdir().unwrap();
    let dir = root.path().join("ds");
    let lens = [23, 1, 40];
    let eps = write(&dir, &lens);
    let ds = Dataset::open(&dir).unwrap();

    assert_eq!(ds.spec(), &spec());
    assert_eq!(ds.num_episodes(), 3);
    assert_eq!(ds.num_frames(), 64);
    assert_eq!(
        ds.tasks(),
        &["play".to_string(), "open the drawer".to_string()]
    );
    let starts: Vec<(usize, usize)> = ds.episodes().iter().map(|e| (e.start, e.end)).collect();
    assert_eq!(starts, vec![(0, 23), (23, 24), (24, 64)]);
    assert_eq!(ds.episodes()[1].tasks, vec!["open the drawer".to_string()]);
    assert_eq!(ds.task_index()[23], 1);
    assert_eq!(ds.timestamps()[24 + 3], 3.0 / 30.0);

    for (e, ep) in eps.iter().enumerate() {
        let info = &ds.episodes()[e];
        for name in [OBS_STATE, OBS_ENV_STATE, ACTION] {
            let f = ds.f32_feature(name).unwrap();
            let got = &f.values[info.start * f.dim()..info.end * f.dim()];
            assert_eq!(
                bits(got),
                bits(ep.f32_feature(name).unwrap()),
                "{name} of episode {e}"
            );
        }
        let k = ds.i64_feature("action_chunk_index").unwrap();
        assert_eq!(
            &k.values[info.frames()],
            ep.i64_feature("action_chunk_index").unwrap()
        );
        // Re-extracting an episode gives back the same buffer content.
        let again = ds.episode_buffer(e).unwrap();
        assert_eq!(
            bits(again.f32_feature(ACTION).unwrap()),
            bits(ep.f32_feature(ACTION).unwrap())
        );
        assert_eq!(
            again.segments().collect::<Vec<_>>(),
            ep.segments().collect::<Vec<_>>()
        );
    }

    // Segments: 7-frame runs, global ids in order, never spanning episodes.
    let segs = ds.segments();
    assert_eq!(segs.len(), 4 + 1 + 6);
    assert!(segs.iter().enumerate().all(|(i, s)| s.index == i));
    assert_eq!((segs[3].start, segs[3].end, segs[3].episode), (21, 23, 0));
    assert_eq!(
        (segs[4].start, segs[4].end, segs[4].episode, segs[4].label),
        (23, 24, 1, 1)
    );
    assert_eq!(ds.segment_at(30).unwrap().index, 5);
    assert_eq!(ds.segment_labels()[segs[5].label], "idle");
    assert_eq!(ds.segment_labels()[segs[6].label], "open_drawer");
}

#[test]
fn stats_match_hand_computation() {
    let root = tempfile::tempdir().unwrap();
    let dir = root.path().join("ds");
    let spec = DatasetSpec::new(10).with_feature(FeatureSpec::float32("x", 2));
    let mut w = DatasetWriter::create(&dir, spec.clone()).unwrap();
    // Episode 0: x = (1, 10), (2, 10); episode 1: x = (3, -10), (4, 10), (5, 10).
    for rows in [
        &[[1.0f32, 10.0], [2.0, 10.0]][..],
        &[[3.0, -10.0], [4.0, 10.0], [5.0, 10.0]][..],
    ] {
        let mut b = w.new_episode("t");
        for r in rows {
            b.push_frame(&[r]).unwrap();
        }
        w.add_episode(&b).unwrap();
    }
    w.finish().unwrap();
    let ds = Dataset::open(&dir).unwrap();
    let s = ds.stats().get("x").unwrap();
    assert_eq!(s.count, 5);
    assert_eq!(s.min, vec![1.0, -10.0]);
    assert_eq!(s.max, vec![5.0, 10.0]);
    // dim 0: mean 3, squared deviations 4+1+0+1+4 = 10 -> var 2.
    // dim 1: mean (10+10-10+10+10)/5 = 6, deviations 4,4,-16,4,4 -> 16*4+256 = 320 -> var 64.
    assert!(
        (s.mean[0] - 3.0).abs() < 1e-12 && (s.mean[1] - 6.0).abs() < 1e-12,
        "{:?}",
        s.mean
    );
    assert!(
        (s.std[0] - 2f64.sqrt()).abs() < 1e-12 && (s.std[1] - 8.0).abs() < 1e-12,
        "{:?}",
        s.std
    );
    // Frame indices 0,1,0,1,2: min 0, max 2, mean 0.8.
    let fi = ds.stats().get("frame_index").unwrap();
    assert_eq!((fi.min[0], fi.max[0]), (0.0, 2.0));
    assert!((fi.mean[0] - 0.8).abs() < 1e-12);
    // What was written equals what the loaded frames give.
    let recomputed = ds.compute_stats();
    let r = recomputed.get("x").unwrap();
    assert_eq!((&r.min, &r.max, r.count), (&s.min, &s.max, s.count));
    assert!(r
        .mean
        .iter()
        .zip(&s.mean)
        .all(|(a, b)| (a - b).abs() < 1e-12));
    assert!(r.std.iter().zip(&s.std).all(|(a, b)| (a - b).abs() < 1e-12));
    // stats.json is LeRobot's shape: lists per stat, count as [n].
    let json: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("meta/stats.json")).unwrap())
            .unwrap();
    assert_eq!(json["x"]["count"], serde_json::json!([5]));
    assert_eq!(json["x"]["max"], serde_json::json!([5.0, 10.0]));
}

fn small(dir: &Path) {
    write(dir, &[10, 12]);
}

fn edit_info(dir: &Path, f: impl FnOnce(&mut serde_json::Value)) {
    let p = dir.join(INFO_PATH);
    let mut v: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&p).unwrap()).unwrap();
    f(&mut v);
    std::fs::write(&p, serde_json::to_string_pretty(&v).unwrap()).unwrap();
}

fn open_err(dir: &Path) -> String {
    Dataset::open(dir)
        .expect_err("opening should fail")
        .to_string()
}

#[test]
fn bad_datasets_give_errors_naming_the_file() {
    let root = tempfile::tempdir().unwrap();
    let fresh = |name: &str| -> PathBuf {
        let d = root.path().join(name);
        small(&d);
        d
    };

    let e = open_err(&root.path().join("nope"));
    assert!(e.contains("nope") && e.contains("not found"), "{e}");

    let d = fresh("no_tasks");
    std::fs::remove_file(d.join("meta/tasks.parquet")).unwrap();
    let e = open_err(&d);
    assert!(e.contains("meta/tasks.parquet: not found"), "{e}");

    let d = fresh("no_data");
    std::fs::remove_file(d.join("data/chunk-000/file-000.parquet")).unwrap();
    let e = open_err(&d);
    assert!(
        e.contains("data/chunk-000/file-000.parquet: not found"),
        "{e}"
    );

    let d = fresh("bad_json");
    std::fs::write(d.join(INFO_PATH), "{ not json").unwrap();
    let e = open_err(&d);
    assert!(e.contains("meta/info.json: invalid JSON"), "{e}");

    let d = fresh("old_version");
    edit_info(&d, |v| v["codebase_version"] = "v2.1".into());
    let e = open_err(&d);
    assert!(e.contains("meta/info.json") && e.contains("v2.1"), "{e}");

    let d = fresh("frames_mismatch");
    edit_info(&d, |v| v["total_frames"] = 21.into());
    let e = open_err(&d);
    assert!(
        e.contains("meta/info.json") && e.contains("total_frames is 21"),
        "{e}"
    );

    let d = fresh("episodes_mismatch");
    edit_info(&d, |v| v["total_episodes"] = 3.into());
    let e = open_err(&d);
    assert!(
        e.contains("meta/info.json") && e.contains("total_episodes is 3"),
        "{e}"
    );

    let d = fresh("wrong_shape");
    edit_info(&d, |v| {
        v["features"]["action"]["shape"] = serde_json::json!([6])
    });
    let e = open_err(&d);
    assert!(
        e.contains("data/chunk-000/file-000.parquet")
            && e.contains("'action'")
            && e.contains("[6]"),
        "{e}"
    );

    let d = fresh("missing_column");
    edit_info(
        &d,
        |v| {
            v["features"]["observation.images.top"] =
                serde_json::json!({"dtype": "float32", "shape": [3], "names": null})
        },
    );
    let e = open_err(&d);
    assert!(
        e.contains("file-000.parquet: missing column 'observation.images.top'"),
        "{e}"
    );

    let d = fresh("unsupported_dtype");
    edit_info(&d, |v| v["features"]["action"]["dtype"] = "float64".into());
    let e = open_err(&d);
    assert!(e.contains("meta/info.json") && e.contains("float64"), "{e}");

    let d = fresh("no_labels");
    edit_info(&d, |v| {
        v["features"]["segment_label"]["info"] = serde_json::Value::Null
    });
    let e = open_err(&d);
    assert!(
        e.contains("meta/info.json") && e.contains("info.labels"),
        "{e}"
    );

    // Errors are one line.
    assert!(!e.contains('\n'));
}

#[test]
fn create_refuses_existing_or_unwritable_targets_before_any_work() {
    let root = tempfile::tempdir().unwrap();
    let dir = root.path().join("ds");
    small(&dir);
    let listing = |p: &Path| {
        let mut v: Vec<_> = std::fs::read_dir(p)
            .unwrap()
            .map(|e| e.unwrap().file_name())
            .collect();
        v.sort();
        v
    };
    let before = listing(root.path());

    match DatasetWriter::create(&dir, spec()) {
        Err(DataError::AlreadyExists { path, .. }) => assert_eq!(path, dir),
        other => panic!("expected AlreadyExists, got {:?}", other.err()),
    }
    // A non-empty directory that is not a dataset is never replaced, even with overwrite.
    let foreign = root.path().join("foreign");
    std::fs::create_dir(&foreign).unwrap();
    std::fs::write(foreign.join("notes.txt"), "keep me").unwrap();
    let e = DatasetWriter::create_with(&foreign, spec(), WriteOptions { overwrite: true })
        .err()
        .unwrap();
    assert!(e.to_string().contains("non-empty directory"), "{e}");
    // A parent that cannot hold directories (a file) fails at create, naming the path.
    let file = root.path().join("plain.txt");
    std::fs::write(&file, "x").unwrap();
    let e = DatasetWriter::create(file.join("ds"), spec())
        .err()
        .unwrap();
    assert!(e.to_string().contains("plain.txt"), "{e}");
    let e = DatasetWriter::create(&file, spec()).err().unwrap();
    assert!(e.to_string().contains("not a directory"), "{e}");
    // A bad spec fails at create too.
    let bad = spec().with_feature(FeatureSpec::float32("index", 1));
    assert!(matches!(
        DatasetWriter::create(root.path().join("new"), bad),
        Err(DataError::Spec(_))
    ));

    let mut after = listing(root.path());
    after.retain(|n| n != "foreign" && n != "plain.txt");
    assert_eq!(after, before, "failed creates left files behind");
}

#[test]
fn overwrite_replaces_a_dataset_and_empty_dirs_are_used() {
    let root = tempfile::tempdir().unwrap();
    let dir = root.path().join("ds");
    small(&dir);
    let mut w = DatasetWriter::create_with(&dir, spec(), WriteOptions { overwrite: true }).unwrap();
    w.add_episode(&episode(&spec(), 0, 5, "again")).unwrap();
    w.finish().unwrap();
    let ds = Dataset::open(&dir).unwrap();
    assert_eq!((ds.num_episodes(), ds.num_frames()), (1, 5));
    assert_eq!(ds.tasks(), &["again".to_string()]);
    assert_eq!(
        std::fs::read_dir(root.path()).unwrap().count(),
        1,
        "no temporary or old dirs left"
    );

    let empty = root.path().join("empty");
    std::fs::create_dir(&empty).unwrap();
    let mut w = DatasetWriter::create(&empty, spec()).unwrap();
    w.add_episode(&episode(&spec(), 0, 3, "t")).unwrap();
    w.finish().unwrap();
    assert_eq!(Dataset::open(&empty).unwrap().num_frames(), 3);
}

#[test]
fn writer_rejects_bad_episodes_without_poisoning() {
    let root = tempfile::tempdir().unwrap();
    let dir = root.path().join("ds");
    let mut w = DatasetWriter::create(&dir, spec()).unwrap();
    let other = DatasetSpec::new(30).with_feature(FeatureSpec::float32("x", 1));
    let mut foreign = EpisodeBuffer::new(&other, "t");
    foreign.push_frame(&[&[1.0]]).unwrap();
    assert!(matches!(
        w.add_episode(&foreign),
        Err(DataError::Episode(_))
    ));
    assert!(matches!(
        w.add_episode(&w.new_episode("empty")),
        Err(DataError::Episode(_))
    ));
    assert_eq!(w.add_episode(&episode(&spec(), 0, 4, "t")).unwrap(), 0);
    let s = w.finish().unwrap();
    assert_eq!((s.total_episodes, s.total_frames, s.total_tasks), (1, 4, 1));
    // Finishing with no episodes is an error and leaves nothing.
    let w = DatasetWriter::create(root.path().join("none"), spec()).unwrap();
    assert!(w.finish().is_err());
    assert!(!root.path().join("none").exists());
    assert_eq!(std::fs::read_dir(root.path()).unwrap().count(), 1);
}

#[test]
fn sampler_windows_gather_dataset_rows() {
    let root = tempfile::tempdir().unwrap();
    let dir = root.path().join("ds");
    write(&dir, &[20, 5, 30]);
    let ds = Dataset::open(&dir).unwrap();
    let split = EpisodeSplit::new(ds.num_episodes(), 0.34, 1).unwrap();
    assert_eq!(split.heldout.len(), 1);
    let s = SequenceSampler::for_policy(&ds, &split.train, 16, 2, 8).unwrap();
    let expected: usize = split
        .train
        .iter()
        .map(|&e| ds.episodes()[e].len().saturating_sub(7))
        .sum();
    assert_eq!(s.len(), expected);
    let mut idx = Vec::new();
    s.gather(&[0, s.len() - 1], &mut idx).unwrap();
    assert_eq!(idx.len(), 32);
    let first = &ds.episodes()[s.windows()[0].episode];
    let last = &ds.episodes()[s.windows()[s.len() - 1].episode];
    assert!(split.train.contains(&first.index) && split.train.contains(&last.index));
    assert_eq!(
        &idx[..2],
        &[first.start, first.start],
        "first window repeats the first frame"
    );
    assert_eq!(idx[31], last.end - 1, "last window repeats the last frame");
    let act = ds.require_f32(ACTION).unwrap();
    assert_eq!(act.row(idx[2]).len(), 7);
    assert!(ds
        .require_f32("nope")
        .unwrap_err()
        .to_string()
        .contains("meta/info.json"));
}

#[test]
fn goal_examples_are_deterministic_and_round_trip() {
    let root = tempfile::tempdir().unwrap();
    let dir = root.path().join("ds");
    write(&dir, &[30, 28, 35, 40, 21]);
    let ds = Dataset::open(&dir).unwrap();
    let split = EpisodeSplit::new(ds.num_episodes(), 0.4, 3).unwrap();
    let g = GoalExamples::select(&ds, &split.heldout, &[], 2, 9).unwrap();
    assert_eq!(
        g,
        GoalExamples::select(&ds, &split.heldout, &[], 2, 9).unwrap()
    );
    assert_eq!(g.labels.len(), 3);
    for l in &g.labels {
        assert_eq!(l.segments.len(), 2);
        for s in &l.segments {
            assert!(split.heldout.contains(&s.episode_index));
            let seg = ds.segments()[s.segment_index];
            assert_eq!(ds.segment_labels()[seg.label], l.label);
            assert_eq!(s.final_frame(), seg.final_frame());
        }
    }
    let frames = g.final_frames("push_block").unwrap();
    assert_eq!(frames.len(), 2);
    g.check(&ds).unwrap();

    let path = g.save_in(&dir).unwrap();
    assert_eq!(GoalExamples::load(&path).unwrap(), g);
    // The dataset still opens with the extra file in it.
    Dataset::open(&dir).unwrap();
    let other = GoalExamples::select(&ds, &split.heldout, &["idle"], 1, 10).unwrap();
    assert_eq!(other.labels.len(), 1);

    let e = GoalExamples::select(&ds, &split.heldout, &["idle"], 1000, 9)
        .unwrap_err()
        .to_string();
    assert!(e.contains("'idle'") && e.contains("1000 requested"), "{e}");
    assert!(GoalExamples::select(&ds, &split.heldout, &["fly"], 1, 9).is_err());
    let e = GoalExamples::load(&root.path().join("missing.json"))
        .unwrap_err()
        .to_string();
    assert!(e.contains("missing.json: not found"), "{e}");
}

#[test]
fn concat_appends_episodes_and_refuses_other_layouts() {
    let root = tempfile::tempdir().unwrap();
    let (a, b) = (root.path().join("a"), root.path().join("b"));
    let eps_a = write(&a, &[12, 5]);
    let eps_b = write(&b, &[9]);
    let (da, db) = (Dataset::open(&a).unwrap(), Dataset::open(&b).unwrap());
    let merged = root.path().join("merged");
    let s = disco_data::concat(&[&da, &db], &merged, WriteOptions::default()).unwrap();
    assert_eq!((s.total_episodes, s.total_frames), (3, 26));
    let m = Dataset::open(&merged).unwrap();
    assert_eq!(m.spec(), da.spec());
    for (e, ep) in eps_a.iter().chain(&eps_b).enumerate() {
        let got = m.episode_buffer(e).unwrap();
        assert_eq!(
            bits(got.f32_feature(OBS_STATE).unwrap()),
            bits(ep.f32_feature(OBS_STATE).unwrap()),
            "episode {e}"
        );
        assert_eq!(got.task(), ep.task());
    }
    // A dataset whose frames mean something else is refused, naming it and both layouts.
    let other = root.path().join("other");
    let spec = DatasetSpec::new(30).with_feature(FeatureSpec::float32(ACTION, 7));
    let mut w = DatasetWriter::create(&other, spec.clone()).unwrap();
    let mut ep = EpisodeBuffer::new(&spec, "t");
    ep.push_frame(&[&[0.0; 7]]).unwrap();
    w.add_episode(&ep).unwrap();
    w.finish().unwrap();
    let d_other = Dataset::open(&other).unwrap();
    let err = disco_data::concat(
        &[&da, &d_other],
        &root.path().join("bad"),
        WriteOptions::default(),
    )
    .unwrap_err()
    .to_string();
    assert!(
        err.contains("other") && err.contains("action float32×7]"),
        "{err}"
    );
    assert!(err.contains("observation.state float32×8"), "{err}");
    assert!(!root.path().join("bad").exists());
}

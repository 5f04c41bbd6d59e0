//! `disco play`: scripted play data written as a LeRobot v3 dataset, plus goal examples.
//!
//! Episodes come from [`disco_sim::play::play_episode`]; each one is an independent RNG stream,
//! so they are generated in parallel (rayon) in chunks and written in order, and the dataset is
//! the same whatever the thread count. A seeded split holds out a fraction of the episodes:
//! goal examples (the final frames of success segments, DynaGuide's guidance targets) are drawn
//! only from it, and later stages train only on the rest. The split is saved beside the data.
//!
//! With cameras (`disco play --camera static,gripper`), each episode is rendered on the worker
//! that generated it: its recorded actions are replayed from the same reset in a fresh
//! playtable (simulation costs ~0.1 ms a frame, rendering 1–6 ms, so replaying is cheap next to
//! it), every replayed state is checked to equal the recorded one bit for bit, and each camera
//! renders the frame before its action is applied, as the state columns are observed. The
//! PNG encoding runs on the worker too. The state, action and segment columns are those of the
//! same run without cameras: rendering reads the simulation and never feeds back into it.

use std::path::{Path, PathBuf};

use anyhow::{bail, Result};
use disco_data::{
    DatasetSpec, DatasetSummary, DatasetWriter, EpisodeBuffer, EpisodeSplit, FeatureSpec,
    GoalExamples, ImageView, WriteOptions, ACTION, OBS_ENV_STATE, OBS_STATE,
};
use disco_sim::play::{play_episode, PlayConfig, PlayEpisode, OTHER};
/// The camera enum is the simulator's; re-exported where play data names its cameras.
pub use disco_sim::render::CameraKind;
use disco_sim::render::{Renderer, RgbImage};
use disco_sim::task::Task;
use disco_sim::{rng_for, sample_reset, PlayTable, Proprio, ResetState, SceneObs, ACTION_DIM};
use rayon::prelude::*;

/// The task string of every play episode (play is undirected).
pub const PLAY_TASK: &str = "play";
/// File (under the dataset root) holding the episode split ([`EpisodeSplit`]).
pub use disco_data::SPLIT_FILE;

/// Settings of `disco play`.
#[derive(Clone, Debug)]
pub struct PlayArgs {
    pub out: PathBuf,
    pub episodes: usize,
    pub seed: u64,
    /// Fraction of episodes held out (goal examples come from them).
    pub heldout: f64,
    /// Goal examples per behaviour.
    pub goal_examples: usize,
    pub overwrite: bool,
    pub config: PlayConfig,
}

/// Names of the proprio dimensions (CALVIN `robot_obs` without the arm joints).
pub const PROPRIO_NAMES: [&str; 8] = [
    "tcp_x",
    "tcp_y",
    "tcp_z",
    "tcp_roll",
    "tcp_pitch",
    "tcp_yaw",
    "gripper_width",
    "gripper_action",
];
/// Names of the scene-state dimensions (CALVIN `scene_obs`).
pub const SCENE_NAMES: [&str; 24] = [
    "door", "drawer", "button", "switch", "bulb", "led", "red_x", "red_y", "red_z", "red_rx",
    "red_ry", "red_rz", "blue_x", "blue_y", "blue_z", "blue_rx", "blue_ry", "blue_rz", "pink_x",
    "pink_y", "pink_z", "pink_rx", "pink_ry", "pink_rz",
];
/// Names of the action dimensions.
pub const ACTION_NAMES: [&str; 7] = ["dx", "dy", "dz", "droll", "dpitch", "dyaw", "gripper"];

/// Every behaviour label a play segment can carry: each task's name, then "other".
pub fn segment_labels() -> Vec<String> {
    Task::ALL
        .iter()
        .map(|t| t.name().to_string())
        .chain([OTHER.to_string()])
        .collect()
}

/// The dataset spec of state-modality playtable data.
pub fn state_spec() -> DatasetSpec {
    DatasetSpec::new(30)
        .with_robot_type("disco_playtable_gripper")
        .with_feature(FeatureSpec::float32(OBS_STATE, 8).with_names(PROPRIO_NAMES))
        .with_feature(FeatureSpec::float32(OBS_ENV_STATE, 24).with_names(SCENE_NAMES))
        .with_feature(FeatureSpec::float32(ACTION, 7).with_names(ACTION_NAMES))
        .with_segment_labels(segment_labels())
}

/// Largest image side `--camera`/`--image-size` accept.
pub const MAX_IMAGE_SIZE: usize = 1024;

/// One entry of `--camera`: a camera name, optionally with `:N` for an N × N image.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct CameraRequest {
    pub kind: CameraKind,
    pub size: Option<usize>,
}

fn parse_size(s: &str, what: &str) -> std::result::Result<usize, String> {
    match s.parse::<usize>() {
        Ok(n) if (1..=MAX_IMAGE_SIZE).contains(&n) => Ok(n),
        _ => Err(format!(
            "{what} '{s}' must be a whole number of pixels from 1 to {MAX_IMAGE_SIZE}"
        )),
    }
}

/// Parses one `--camera` entry: `static`, `gripper`, `static:128`, ...
pub fn parse_camera_request(s: &str) -> std::result::Result<CameraRequest, String> {
    let (name, size) = match s.split_once(':') {
        Some((n, size)) => (n, Some(parse_size(size, "image size")?)),
        None => (s, None),
    };
    let kind = name.parse::<CameraKind>()?;
    Ok(CameraRequest { kind, size })
}

/// Parses `--image-size`.
pub fn parse_image_size(s: &str) -> std::result::Result<usize, String> {
    parse_size(s, "image size")
}

/// A camera to render, with its square image size in pixels.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct PlayCamera {
    pub kind: CameraKind,
    pub size: usize,
}

/// The cameras of `--camera` entries: each at its own `:N`, else at `image_size`, else at
/// CALVIN's size. A camera listed twice, or `image_size` without cameras, is an error.
pub fn resolve_cameras(
    requests: &[CameraRequest],
    image_size: Option<usize>,
) -> Result<Vec<PlayCamera>> {
    if requests.is_empty() && image_size.is_some() {
        bail!("--image-size needs --camera (static, gripper or both)");
    }
    let mut out: Vec<PlayCamera> = Vec::new();
    for r in requests {
        if out.iter().any(|c| c.kind == r.kind) {
            bail!("--camera lists '{}' twice", r.kind.name());
        }
        out.push(PlayCamera {
            kind: r.kind,
            size: r.size.or(image_size).unwrap_or(r.kind.default_size()),
        });
    }
    Ok(out)
}

/// The dataset spec of play data with these cameras: [`state_spec`] plus one image feature
/// per camera, in the order given.
pub fn play_spec(cameras: &[PlayCamera]) -> DatasetSpec {
    with_cameras(state_spec(), cameras)
}

/// `spec` plus one image feature per camera, in the order given: how every dataset of
/// rendered frames (play data, recorded rollouts) stores them.
pub(crate) fn with_cameras(spec: DatasetSpec, cameras: &[PlayCamera]) -> DatasetSpec {
    cameras.iter().fold(spec, |spec, c| {
        spec.with_feature(FeatureSpec::image(c.kind.feature(), c.size, c.size))
    })
}

/// What `disco play` wrote.
#[derive(Debug)]
pub struct PlaySummary {
    pub dataset: DatasetSummary,
    pub heldout_episodes: usize,
    /// Goal-example labels written, and labels skipped for lack of held-out segments.
    pub goal_labels: Vec<String>,
    pub goal_labels_skipped: Vec<(String, usize)>,
    /// Segments per label over the whole dataset.
    pub label_counts: Vec<(String, usize)>,
}

/// Renders `cameras` at every frame of an episode recorded from `reset`, by replaying its
/// `action`s in a fresh playtable: each replayed state is checked to equal the recorded
/// `proprio` and `scene` bit for bit, and `frame(t, views)` gets every camera's view before
/// action `t` is applied, as the state columns are observed. Simulating costs ~0.1 ms a frame
/// against 1–6 ms of rendering, so replaying is cheap next to rendering, and the recording
/// run never has to keep frames. `what` names the episode in errors. Used for play data and
/// for teacher datasets (`disco collect` with an image policy), so both render alike.
pub(crate) fn render_replayed(
    what: &str,
    reset: &ResetState,
    proprio: &[Proprio],
    scene: &[SceneObs],
    action: &[[f32; ACTION_DIM]],
    cameras: &[PlayCamera],
    mut frame: impl FnMut(usize, &[ImageView<'_>]) -> Result<()>,
) -> Result<()> {
    if proprio.len() != action.len() || scene.len() != action.len() {
        bail!(
            "{what}: {} proprio and {} scene states recorded for {} actions",
            proprio.len(),
            scene.len(),
            action.len()
        );
    }
    let same = |a: &[f32], b: &[f32]| a.iter().zip(b).all(|(x, y)| x.to_bits() == y.to_bits());
    let mut env = PlayTable::new(reset);
    let mut renderer = Renderer::new();
    let mut images: Vec<RgbImage> = cameras
        .iter()
        .map(|c| RgbImage::new(c.size, c.size))
        .collect();
    for (t, a) in action.iter().enumerate() {
        if !same(&env.proprio().0, &proprio[t].0) || !same(&env.scene_obs().0, &scene[t].0) {
            bail!(
                "{what}: replaying its actions from its reset for the cameras left the recorded \
                 states at frame {t} (the simulation is not deterministic, or the episode did not \
                 start from the reset it is replayed from)"
            );
        }
        for (c, image) in cameras.iter().zip(&mut images) {
            renderer.render_into(&env, &c.kind.camera(&env, c.size), image);
        }
        let views: Vec<ImageView> = images.iter().map(RgbImage::view).collect();
        frame(t, &views)?;
        env.step(a)?;
    }
    Ok(())
}

/// Episode `index` of `ep` as a dataset buffer, with its camera frames rendered by replaying
/// its actions (see the module docs).
fn episode_buffer(
    spec: &DatasetSpec,
    ep: &PlayEpisode,
    cameras: &[PlayCamera],
    seed: u64,
    index: usize,
) -> Result<EpisodeBuffer> {
    let mut buf = EpisodeBuffer::with_capacity(spec, PLAY_TASK, ep.len());
    if cameras.is_empty() {
        for seg in &ep.segments {
            buf.begin_segment(&seg.label)?;
            for t in seg.start..seg.end {
                buf.push_frame(&[&ep.proprio[t].0, &ep.scene[t].0, &ep.action[t]])?;
            }
        }
        return Ok(buf);
    }
    // The frames are rendered in order, so the segments must tile the episode.
    let mut covered = 0;
    for seg in &ep.segments {
        if seg.start != covered {
            bail!(
                "play episode {index}: segment at frame {} does not follow frame {covered}",
                seg.start
            );
        }
        covered = seg.end;
    }
    if covered != ep.len() {
        bail!(
            "play episode {index}: its segments cover {covered} of {} frames",
            ep.len()
        );
    }
    // The reset `play_episode` starts from (the first draw of the episode's RNG stream).
    let reset = sample_reset(None, &mut rng_for(seed, index as u64));
    let mut segments = ep.segments.iter().peekable();
    render_replayed(
        &format!("play episode {index}"),
        &reset,
        &ep.proprio,
        &ep.scene,
        &ep.action,
        cameras,
        |t, views| {
            while let Some(seg) = segments.next_if(|s| s.start == t) {
                buf.begin_segment(&seg.label)?;
            }
            buf.push_frame_with_images(
                &[&ep.proprio[t].0, &ep.scene[t].0, &ep.action[t]],
                &[],
                views,
            )?;
            Ok(())
        },
    )?;
    Ok(buf)
}

/// Generates and writes the play dataset, then the split and the goal examples.
pub fn write_play_dataset(args: &PlayArgs) -> Result<PlaySummary> {
    write_play_dataset_with_cameras(args, &[])
}

/// [`write_play_dataset`], with every frame also rendered by `cameras` and stored as their
/// image features (see [`play_spec`]); no cameras is exactly [`write_play_dataset`].
pub fn write_play_dataset_with_cameras(
    args: &PlayArgs,
    cameras: &[PlayCamera],
) -> Result<PlaySummary> {
    if args.episodes == 0 {
        bail!("--episodes must be at least 1");
    }
    if args.goal_examples == 0 {
        bail!("--goal-examples must be at least 1");
    }
    if !(args.heldout > 0.0 && args.heldout < 1.0) {
        bail!(
            "--heldout {} must be in (0, 1): the goal examples come from the held-out episodes",
            args.heldout
        );
    }
    args.config.validate().map_err(anyhow::Error::msg)?;
    let options = WriteOptions {
        overwrite: args.overwrite,
    };
    let spec = play_spec(cameras);
    // Fails here, before any simulation, when the output is unwritable or already a dataset
    // (or, with --overwrite, is something else than a dataset or an empty directory: that is
    // never replaced, and its error names the directory already).
    let mut writer =
        DatasetWriter::create_with(&args.out, spec.clone(), options).map_err(|e| match e {
            e @ disco_data::DataError::NotADataset { .. } => anyhow::Error::new(e),
            e => anyhow::Error::new(e)
                .context(format!("cannot write a dataset at {}", args.out.display())),
        })?;
    let pb = crate::progress::bar(args.episodes as u64, "episodes");
    let labels = segment_labels();
    let mut counts = vec![0usize; labels.len()];
    // Episodes are generated (and rendered) a chunk at a time and written in order; with
    // cameras a chunk holds its PNG frames in memory, so it is smaller.
    let per_thread = if cameras.is_empty() { 4 } else { 2 };
    let chunk = rayon::current_num_threads().max(1) * per_thread;
    for start in (0..args.episodes).step_by(chunk) {
        let end = (start + chunk).min(args.episodes);
        let episodes: Vec<(Vec<String>, EpisodeBuffer)> = (start..end)
            .into_par_iter()
            .map(|i| -> Result<_> {
                let ep = play_episode(&args.config, args.seed, i as u64)?;
                let buf = episode_buffer(&spec, &ep, cameras, args.seed, i)?;
                pb.inc(1);
                Ok((ep.segments.into_iter().map(|s| s.label).collect(), buf))
            })
            .collect::<Result<_>>()?;
        for (segment_labels, buf) in &episodes {
            for label in segment_labels {
                counts[labels
                    .iter()
                    .position(|l| l == label)
                    .expect("label in vocabulary")] += 1;
            }
            writer.add_episode(buf)?;
        }
    }
    pb.finish_and_clear();
    let dataset = writer.finish()?;

    let split = EpisodeSplit::new(args.episodes, args.heldout, args.seed)?;
    split.write(&args.out)?;
    let data = disco_data::Dataset::open(&args.out)?;
    let mut goal_labels = Vec::new();
    let mut skipped = Vec::new();
    for label in labels.iter().filter(|l| l.as_str() != OTHER) {
        let available = data
            .segments()
            .iter()
            .filter(|s| {
                split.heldout.binary_search(&s.episode).is_ok()
                    && data.segment_labels()[s.label] == *label
            })
            .count();
        if available >= args.goal_examples {
            goal_labels.push(label.clone());
        } else {
            skipped.push((label.clone(), available));
        }
    }
    if !goal_labels.is_empty() {
        let refs: Vec<&str> = goal_labels.iter().map(String::as_str).collect();
        GoalExamples::select(&data, &split.heldout, &refs, args.goal_examples, args.seed)?
            .save_in(&args.out)?;
    }
    Ok(PlaySummary {
        dataset,
        heldout_episodes: split.heldout.len(),
        goal_labels,
        goal_labels_skipped: skipped,
        label_counts: labels.into_iter().zip(counts).collect(),
    })
}

/// Writes the episode split of the dataset at `root` ([`EpisodeSplit::write`]).
pub(crate) fn write_split(root: &Path, train: &[usize], heldout: &[usize]) -> Result<()> {
    let split = EpisodeSplit {
        heldout: heldout.to_vec(),
        train: train.to_vec(),
    };
    split.write(root)?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn camera_arguments_resolve_to_sizes() {
        let req = |s: &str| parse_camera_request(s).unwrap();
        let cams = resolve_cameras(&[req("static"), req("gripper")], None).unwrap();
        assert_eq!(
            cams,
            [
                PlayCamera {
                    kind: CameraKind::Static,
                    size: 200
                },
                PlayCamera {
                    kind: CameraKind::Gripper,
                    size: 84
                }
            ]
        );
        let cams = resolve_cameras(&[req("gripper"), req("static:128")], Some(64)).unwrap();
        assert_eq!(
            cams.iter().map(|c| (c.kind, c.size)).collect::<Vec<_>>(),
            [(CameraKind::Gripper, 64), (CameraKind::Static, 128)]
        );
        assert!(resolve_cameras(&[], None).unwrap().is_empty());
        assert!(resolve_cameras(&[], Some(32)).is_err());
        assert!(resolve_cameras(&[req("static"), req("static:8")], None).is_err());
        for bad in [
            "",
            "wrist",
            "static:",
            "static:-1",
            "static:1025",
            "static:x",
        ] {
            assert!(parse_camera_request(bad).is_err(), "{bad}");
        }
        let spec = play_spec(&cams);
        assert_eq!(spec.features.len(), 5);
        assert_eq!(
            spec.feature("observation.images.static").unwrap().dim,
            128 * 128 * 3
        );
        assert_eq!(play_spec(&[]), state_spec());
    }

    #[test]
    fn overwrite_replaces_only_a_dataset_and_stale_temporaries_go() {
        let root = tempfile::tempdir().unwrap();
        let out = root.path().join("play");
        let args = |overwrite| PlayArgs {
            out: out.clone(),
            episodes: 2,
            seed: 0,
            heldout: 0.5,
            goal_examples: 1,
            overwrite,
            config: PlayConfig::default(),
        };
        // What a `disco play` killed mid-write leaves beside its output (pid_max is at most
        // 2^22 on Linux, so that process is gone).
        let stale = root.path().join(".play.tmp-999999999-0");
        std::fs::create_dir_all(stale.join("data/chunk-000")).unwrap();
        write_play_dataset(&args(false)).unwrap();
        assert!(
            !stale.exists(),
            "the killed run's temporary directory is left"
        );
        write_play_dataset(&args(true)).unwrap();
        let names: Vec<_> = std::fs::read_dir(root.path())
            .unwrap()
            .map(|e| e.unwrap().file_name())
            .collect();
        assert_eq!(names, ["play"]);
        // A directory that is not a dataset is refused, in one line naming it, and kept.
        std::fs::remove_file(out.join(disco_data::INFO_PATH)).unwrap();
        let err = format!("{:#}", write_play_dataset(&args(true)).unwrap_err());
        assert!(
            err.starts_with(&format!(
                "{} is not a dataset: refusing to overwrite it",
                out.display()
            )) && !err.contains('\n'),
            "{err}"
        );
        assert!(out.join(SPLIT_FILE).is_file());
    }
}

//! The playtable as an [`Environment`]: CALVIN's tabletop with its tasks, strict predicates,
//! DynaGuide's early stop and event detection, its static and gripper cameras, and the layout
//! of its datasets.

use anyhow::Result;
use disco_data::{DatasetSpec, FeatureSpec, ACTION, OBS_ENV_STATE, OBS_STATE};
use disco_sim::play::OTHER;
use disco_sim::render::{CameraKind, Renderer};
use disco_sim::{
    detect, early_stop, sample_reset, PlayTable, ResetState, Snapshot, Task, ACTION_DIM,
    PROPRIO_DIM, SCENE_DIM,
};
use rand_chacha::ChaCha8Rng;

use super::{CameraView, EnvSpec, EnvTask, Environment, ObsFeature};

/// One playtable episode: the table, the task it is asked (none for play data, which follows
/// scripted skills), and the snapshots its predicates compare, the start and the current one
/// (taken once per step and shared by every question the engine asks).
pub struct Playtable {
    table: PlayTable,
    task: Option<Task>,
    start: Snapshot,
    now: Snapshot,
}

impl Playtable {
    /// An episode of `task` (or of no task) starting from `reset`.
    pub fn from_reset(reset: &ResetState, task: Option<Task>) -> Self {
        let table = PlayTable::new(reset);
        let start = table.snapshot();
        Self {
            table,
            task,
            start,
            now: start,
        }
    }

    /// The table itself, as it is now.
    pub fn table(&self) -> &PlayTable {
        &self.table
    }

    /// The current snapshot (scene, proprio, contacts).
    pub fn snapshot(&self) -> &Snapshot {
        &self.now
    }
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

/// The `robot_type` of every playtable dataset (`info.json`).
pub const PLAYTABLE_ROBOT_TYPE: &str = "disco_playtable_gripper";

/// The dataset spec of state-modality playtable data.
pub fn state_spec() -> DatasetSpec {
    DatasetSpec::new(30)
        .with_robot_type(PLAYTABLE_ROBOT_TYPE)
        .with_feature(FeatureSpec::float32(OBS_STATE, 8).with_names(PROPRIO_NAMES))
        .with_feature(FeatureSpec::float32(OBS_ENV_STATE, 24).with_names(SCENE_NAMES))
        .with_feature(FeatureSpec::float32(ACTION, 7).with_names(ACTION_NAMES))
        .with_segment_labels(segment_labels())
}

/// The cameras in [`CameraKind::ALL`] order, so a [`CameraView`]'s index is the kind's.
const CAMERAS: [&str; 2] = [CameraKind::ALL[0].name(), CameraKind::ALL[1].name()];

impl CameraView {
    /// The playtable's camera `kind` at `size` × `size` pixels.
    pub fn of(kind: CameraKind, size: usize) -> Self {
        let index = CameraKind::ALL
            .iter()
            .position(|&k| k == kind)
            .expect("CameraKind::ALL lists every kind");
        CameraView { index, size }
    }

    /// The playtable camera this view shows.
    pub fn kind(&self) -> CameraKind {
        CameraKind::ALL[self.index]
    }
}

impl EnvTask for Task {
    type Env = Playtable;

    fn name(&self) -> &'static str {
        Task::name(self)
    }

    fn event(&self) -> &'static str {
        Task::event(self).name()
    }
}

impl Environment for Playtable {
    type Task = Task;
    type Renderer = Renderer;

    const SPEC: EnvSpec = EnvSpec {
        name: "the playtable",
        features: &[
            ObsFeature {
                name: OBS_STATE,
                dim: PROPRIO_DIM,
            },
            ObsFeature {
                name: OBS_ENV_STATE,
                dim: SCENE_DIM,
            },
        ],
        action_dim: ACTION_DIM,
        cameras: &CAMERAS,
    };

    /// The reset the engine has always drawn: [`sample_reset`] for the task.
    fn reset(task: Task, rng: &mut ChaCha8Rng) -> Self {
        Self::from_reset(&sample_reset(Some(task), rng), Some(task))
    }

    fn step(&mut self, action: &[f32]) -> Result<()> {
        let action: &[f32; ACTION_DIM] = action.try_into().map_err(|_| {
            anyhow::anyhow!(
                "a playtable action has {ACTION_DIM} values, not {}",
                action.len()
            )
        })?;
        self.table.step(action)?;
        self.now = self.table.snapshot();
        Ok(())
    }

    fn observe(&self, frame: &mut [f32]) {
        frame[..PROPRIO_DIM].copy_from_slice(&self.now.proprio.0);
        frame[PROPRIO_DIM..].copy_from_slice(&self.now.scene.0);
    }

    fn success(&self) -> bool {
        self.task
            .is_some_and(|task| task.success(&self.start, &self.now))
    }

    fn interacted(&self) -> bool {
        early_stop(&self.start, &self.now)
    }

    fn event(&self) -> Option<&'static str> {
        detect(&self.start, &self.now).map(|e| e.name())
    }

    fn dataset_spec() -> DatasetSpec {
        state_spec()
    }

    fn render(&self, view: CameraView, renderer: &mut Renderer, rgb: &mut [u8]) {
        let camera = view.kind().camera(&self.table, view.size);
        renderer.render_rgb(&self.table, &camera, rgb);
    }
}

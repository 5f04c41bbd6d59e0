//! Episode datasets on disk in LeRobot's v3.0 layout, their statistics, windowed sampling with
//! edge padding, train/validation splits and goal-example sets.
//!
//! A dataset directory looks like this (LeRobot v3.0, so it loads with pandas/pyarrow and with
//! `lerobot.datasets.lerobot_dataset.LeRobotDataset(repo_id, root=DIR)`):
//!
//! ```text
//! meta/info.json                        codebase_version "v3.0", fps, features, totals, paths
//! meta/stats.json                       per-column, per-dimension min/max/mean/std/count
//! meta/tasks.parquet                    task_index + task (the pandas index, as LeRobot reads it)
//! meta/episodes/chunk-000/file-000.parquet   one row per episode: length, tasks, frame range,
//!                                       data file, stats/<column>/<stat>
//! data/chunk-000/file-000.parquet       one row per frame, one row group per episode
//! ```
//!
//! Per-frame columns: the declared features (`float32`/`int64` vectors, e.g.
//! `observation.state`, `observation.environment_state`, `action`; RGB camera images, e.g.
//! `observation.images.static`, as PNG files in LeRobot's `image` struct column), then `timestamp`,
//! `frame_index`, `episode_index`, `index`, `task_index`, and, when the spec has segment labels,
//! `segment_index` (dataset-global segment id) and `segment_label` (index into the vocabulary in
//! `info.json` at `features.segment_label.info.labels`).
//!
//! Write with [`DatasetWriter`] + [`EpisodeBuffer`] (images through
//! [`EpisodeBuffer::push_frame_with_images`]), read with [`Dataset::open`] (images on request
//! with [`Dataset::image`] / [`Dataset::images`]), sample with
//! [`SequenceSampler`], split with [`EpisodeSplit`], pick goals with [`GoalExamples`].

mod columns;
mod concat;
mod episode;
mod error;
mod goals;
mod image;
mod info;
mod reader;
mod sampler;
mod spec;
mod split;
mod stats;
mod tasks;
mod writer;

pub use concat::{concat, describe_layout};
pub use episode::EpisodeBuffer;
pub use error::{DataError, Result};
pub use goals::{GoalExamples, GoalSegment, LabelExamples, GOAL_EXAMPLES_FILE};
pub use image::{ImageSize, ImageView, RgbImage};
pub use info::{CODEBASE_VERSION, DEFAULT_DATA_PATH, INFO_PATH, STATS_PATH, TASKS_PATH};
pub use reader::{Dataset, EpisodeInfo, FeatureView, Segment};
pub use sampler::{SequenceSampler, Window};
pub use spec::{
    DatasetSpec, Dtype, FeatureSpec, ACTION, EPISODE_INDEX, FRAME_INDEX, INDEX, OBS_ENV_STATE,
    OBS_STATE, RESERVED_NAMES, SEGMENT_INDEX, SEGMENT_LABEL, TASK_INDEX, TIMESTAMP,
};
pub use split::{EpisodeSplit, SPLIT_FILE};
pub use stats::{DatasetStats, FeatureStats};
pub use writer::{DatasetSummary, DatasetWriter, WriteOptions};

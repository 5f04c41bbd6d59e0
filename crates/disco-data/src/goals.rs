//! Goal-example sets: for each behaviour label, a few example segments whose final frames show
//! what that behaviour achieves (DynaGuide steers towards the latent of such goal states).
//!
//! Examples are drawn from a held-out set of episodes (so they are not frames the models were
//! trained on), chosen per label with a seeded shuffle, and saved as a small JSON file that
//! names the dataset frames it refers to. The set stores frame indices only, never data, so it
//! stays valid as long as the dataset it points to is unchanged; [`GoalExamples::check`]
//! verifies that against a loaded dataset.

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::error::{DataError, Result};
use crate::reader::Dataset;
use crate::split::SplitMix64;

/// File name used by [`GoalExamples::save_in`] / [`GoalExamples::load_from`].
pub const GOAL_EXAMPLES_FILE: &str = "goal_examples.json";

const FORMAT_VERSION: u32 = 1;

/// One example: a segment of the source dataset (frames `start..end`, dataset-global).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct GoalSegment {
    pub episode_index: usize,
    pub segment_index: usize,
    pub start: usize,
    pub end: usize,
}

impl GoalSegment {
    /// The frame whose state is the goal (the segment's last frame).
    pub fn final_frame(&self) -> usize {
        self.end - 1
    }
}

/// The examples of one label.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct LabelExamples {
    pub label: String,
    pub segments: Vec<GoalSegment>,
}

/// Example segments per behaviour label.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct GoalExamples {
    pub version: u32,
    /// The dataset the frame indices refer to, as given when selecting.
    pub dataset: PathBuf,
    pub seed: u64,
    pub per_label: usize,
    /// The episodes examples were drawn from (the held-out split).
    pub episodes: Vec<usize>,
    pub labels: Vec<LabelExamples>,
}

/// A stable per-label stream: FNV-1a of the label mixed into the seed, so adding a label
/// does not change the examples of the others.
fn label_seed(seed: u64, label: &str) -> u64 {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for b in label.bytes() {
        h ^= u64::from(b);
        h = h.wrapping_mul(0x0000_0100_0000_01b3);
    }
    seed ^ h
}

impl GoalExamples {
    /// Picks `per_label` segments of each of `labels` (all labels of the dataset when empty)
    /// among the segments of `episodes`, deterministically for `seed`.
    ///
    /// A label with fewer than `per_label` segments in those episodes is an error rather than
    /// a silently smaller set.
    pub fn select(
        dataset: &Dataset,
        episodes: &[usize],
        labels: &[&str],
        per_label: usize,
        seed: u64,
    ) -> Result<Self> {
        if dataset.segment_labels().is_empty() {
            return Err(DataError::Argument(format!(
                "{}: the dataset has no segment labels to draw goal examples from",
                dataset.root().display()
            )));
        }
        if per_label == 0 {
            return Err(DataError::Argument("per_label must be positive".into()));
        }
        if let Some(&bad) = episodes.iter().find(|&&e| e >= dataset.num_episodes()) {
            return Err(DataError::Argument(format!(
                "episode {bad} out of range ({} episodes)",
                dataset.num_episodes()
            )));
        }
        let mut held_out = episodes.to_vec();
        held_out.sort_unstable();
        held_out.dedup();
        let wanted: Vec<&str> = if labels.is_empty() {
            dataset
                .segment_labels()
                .iter()
                .map(String::as_str)
                .collect()
        } else {
            labels.to_vec()
        };
        let mut out = Vec::with_capacity(wanted.len());
        for label in wanted {
            let id = dataset
                .segment_labels()
                .iter()
                .position(|l| l == label)
                .ok_or_else(|| {
                    DataError::Argument(format!(
                        "unknown label '{label}' (the dataset has: {})",
                        dataset.segment_labels().join(", ")
                    ))
                })?;
            let mut candidates: Vec<GoalSegment> = dataset
                .segments()
                .iter()
                .filter(|s| s.label == id && held_out.binary_search(&s.episode).is_ok())
                .map(|s| GoalSegment {
                    episode_index: s.episode,
                    segment_index: s.index,
                    start: s.start,
                    end: s.end,
                })
                .collect();
            if candidates.len() < per_label {
                return Err(DataError::Argument(format!(
                    "label '{label}' has {} segments in the {} held-out episodes, {per_label} requested",
                    candidates.len(),
                    held_out.len()
                )));
            }
            SplitMix64::new(label_seed(seed, label)).partial_shuffle(&mut candidates, per_label);
            let mut chosen = candidates[..per_label].to_vec();
            chosen.sort_by_key(|s| s.segment_index);
            out.push(LabelExamples {
                label: label.to_string(),
                segments: chosen,
            });
        }
        Ok(GoalExamples {
            version: FORMAT_VERSION,
            dataset: dataset.root().to_path_buf(),
            seed,
            per_label,
            episodes: held_out,
            labels: out,
        })
    }

    /// The examples of `label`.
    pub fn get(&self, label: &str) -> Option<&[GoalSegment]> {
        self.labels
            .iter()
            .find(|l| l.label == label)
            .map(|l| l.segments.as_slice())
    }

    /// The goal frames (dataset-global) of `label`'s examples.
    pub fn final_frames(&self, label: &str) -> Option<Vec<usize>> {
        self.get(label)
            .map(|s| s.iter().map(GoalSegment::final_frame).collect())
    }

    /// Checks every example still matches a segment of `dataset` with the same label.
    pub fn check(&self, dataset: &Dataset) -> Result<()> {
        for l in &self.labels {
            let id = dataset.segment_labels().iter().position(|x| *x == l.label);
            for g in &l.segments {
                let ok = dataset.segments().iter().any(|s| {
                    Some(s.label) == id
                        && s.index == g.segment_index
                        && s.episode == g.episode_index
                        && (s.start, s.end) == (g.start, g.end)
                });
                if !ok {
                    return Err(DataError::invalid(
                        dataset.root(),
                        format!(
                            "goal example segment {} ('{}', frames {}..{}) does not match this dataset",
                            g.segment_index, l.label, g.start, g.end
                        ),
                    ));
                }
            }
        }
        Ok(())
    }

    /// Writes the set as pretty JSON, atomically ([`disco_io::write_atomic`]).
    pub fn save(&self, path: &Path) -> Result<()> {
        let text = serde_json::to_string_pretty(self).map_err(|e| DataError::json(path, e))?;
        if let Some(parent) = path.parent().filter(|p| !p.as_os_str().is_empty()) {
            std::fs::create_dir_all(parent).map_err(|e| DataError::io(parent, e))?;
        }
        disco_io::write_atomic(path, text.as_bytes()).map_err(DataError::from)
    }

    /// Saves as `dir/goal_examples.json` (a dataset directory or a separate one).
    pub fn save_in(&self, dir: &Path) -> Result<PathBuf> {
        let path = dir.join(GOAL_EXAMPLES_FILE);
        self.save(&path)?;
        Ok(path)
    }

    pub fn load(path: &Path) -> Result<Self> {
        let text = std::fs::read_to_string(path).map_err(|e| DataError::io(path, e))?;
        let g: GoalExamples = serde_json::from_str(&text).map_err(|e| DataError::json(path, e))?;
        if g.version != FORMAT_VERSION {
            return Err(DataError::invalid(
                path,
                format!(
                    "version {} is not supported (expected {FORMAT_VERSION})",
                    g.version
                ),
            ));
        }
        if let Some(s) = g
            .labels
            .iter()
            .flat_map(|l| &l.segments)
            .find(|s| s.end <= s.start)
        {
            return Err(DataError::invalid(
                path,
                format!("segment {} has an empty frame range", s.segment_index),
            ));
        }
        Ok(g)
    }

    /// Loads `dir/goal_examples.json`.
    pub fn load_from(dir: &Path) -> Result<Self> {
        Self::load(&dir.join(GOAL_EXAMPLES_FILE))
    }
}

//! A LeRobot v3 dataset read into numpy arrays: `disco.Dataset`.
//!
//! Vector features come whole as `frames × dim` arrays; images are decoded on request, one
//! frame range at a time, since a play dataset's PNGs decoded at once would not fit in memory.
//! [`write_dataset`] writes one from numpy arrays (an environment's play data or teacher
//! rollouts recorded in Python).

use std::path::PathBuf;

use disco_data::{
    Dataset, DatasetSpec, DatasetWriter, Dtype, EpisodeBuffer, EpisodeSplit, FeatureSpec,
    GoalExamples, WriteOptions,
};
use numpy::ndarray::{Array1, Array2, Array4};
use numpy::{IntoPyArray, PyArray1, PyArray2, PyArray4, PyReadonlyArray2, PyUntypedArrayMethods};
use pyo3::prelude::*;
use pyo3::types::PyAny;

use crate::errors::{bad_value, failed};

/// A dataset opened from its root directory (the one holding `meta/info.json`).
#[pyclass(module = "disco._disco", name = "DatasetCore")]
pub struct DatasetCore {
    dataset: Dataset,
}

#[pymethods]
impl DatasetCore {
    #[new]
    fn new(py: Python<'_>, path: PathBuf) -> PyResult<Self> {
        let dataset = py
            .detach(|| Dataset::open(&path))
            .map_err(|e| failed(e.into()))?;
        Ok(Self { dataset })
    }

    /// Every declared feature: `(name, dtype, dim)`, dtype `float32`, `int64` or `image`.
    fn features(&self) -> Vec<(String, &'static str, usize)> {
        self.dataset
            .spec()
            .features
            .iter()
            .map(|f| (f.name.clone(), f.dtype.as_str(), f.dim))
            .collect()
    }

    /// A vector feature's values, `frames × dim` (float32 or int64).
    fn column<'py>(&self, py: Python<'py>, name: &str) -> PyResult<Bound<'py, PyAny>> {
        let spec = self
            .dataset
            .spec()
            .features
            .iter()
            .find(|f| f.name == name)
            .ok_or_else(|| bad_value(format!("{}: no feature {name:?}", self.root())))?;
        let frames = self.dataset.num_frames();
        Ok(match spec.dtype {
            Dtype::Float32 => {
                let v = self
                    .dataset
                    .f32_feature(name)
                    .expect("a declared float32 feature");
                Array2::from_shape_vec((frames, v.dim()), v.values.to_vec())
                    .expect("frames × dim values")
                    .into_pyarray(py)
                    .into_any()
            }
            Dtype::Int64 => {
                let v = self
                    .dataset
                    .i64_feature(name)
                    .expect("a declared int64 feature");
                Array2::from_shape_vec((frames, v.dim()), v.values.to_vec())
                    .expect("frames × dim values")
                    .into_pyarray(py)
                    .into_any()
            }
            _ => {
                return Err(bad_value(format!(
                    "{}: {name:?} is an image feature: read it with images()",
                    self.root()
                )))
            }
        })
    }

    /// Frames `start..end` of the image feature `name`, decoded: `frames × H × W × 3` bytes.
    fn images<'py>(
        &self,
        py: Python<'py>,
        name: &str,
        start: usize,
        end: usize,
    ) -> PyResult<Bound<'py, PyArray4<u8>>> {
        if start > end || end > self.dataset.num_frames() {
            return Err(bad_value(format!(
                "{}: frames {start}..{end} are outside 0..{}",
                self.root(),
                self.dataset.num_frames()
            )));
        }
        let images = py
            .detach(|| self.dataset.images(name, start..end))
            .map_err(|e| failed(e.into()))?;
        let (h, w) = images.first().map_or((0, 0), |i| (i.height, i.width));
        let bytes: Vec<u8> = images.into_iter().flat_map(|i| i.rgb).collect();
        Ok(Array4::from_shape_vec((end - start, h, w, 3), bytes)
            .expect("frames of one size")
            .into_pyarray(py))
    }

    /// Each episode's frames as `episodes × 2` (start, end), dataset-global.
    fn episodes<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray2<i64>> {
        let e = self.dataset.episodes();
        let flat = e
            .iter()
            .flat_map(|e| [e.start as i64, e.end as i64])
            .collect();
        Array2::from_shape_vec((e.len(), 2), flat)
            .expect("two values per episode")
            .into_pyarray(py)
    }

    /// Each frame's index into `tasks`.
    fn task_index<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray1<i64>> {
        Array1::from(self.dataset.task_index().to_vec()).into_pyarray(py)
    }

    fn timestamps<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray1<f32>> {
        Array1::from(self.dataset.timestamps().to_vec()).into_pyarray(py)
    }

    fn tasks(&self) -> Vec<String> {
        self.dataset.tasks().to_vec()
    }

    /// Labelled behaviour segments as `segments × 4` (episode, label index, start, end).
    fn segments<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray2<i64>> {
        let s = self.dataset.segments();
        let flat = s
            .iter()
            .flat_map(|s| {
                [
                    s.episode as i64,
                    s.label as i64,
                    s.start as i64,
                    s.end as i64,
                ]
            })
            .collect();
        Array2::from_shape_vec((s.len(), 4), flat)
            .expect("four values per segment")
            .into_pyarray(py)
    }

    fn segment_labels(&self) -> Vec<String> {
        self.dataset.segment_labels().to_vec()
    }

    #[getter]
    fn num_frames(&self) -> usize {
        self.dataset.num_frames()
    }

    #[getter]
    fn num_episodes(&self) -> usize {
        self.dataset.num_episodes()
    }

    #[getter]
    fn fps(&self) -> u32 {
        self.dataset.spec().fps
    }

    #[getter]
    fn root(&self) -> String {
        self.dataset.root().display().to_string()
    }
}

/// One episode as Python gives it: each feature's `frames × dim` values, its task string, and
/// where each labelled segment starts (`(label, first frame)`, the first at frame 0).
#[derive(FromPyObject)]
#[pyo3(from_item_all)]
pub struct EpisodeArgs<'py> {
    features: Vec<(String, PyReadonlyArray2<'py, f32>)>,
    task: String,
    segments: Vec<(String, usize)>,
}

/// One episode's checked values: each feature's `len × dim` values in feature order.
struct Checked<'a> {
    columns: Vec<Vec<f32>>,
    len: usize,
    task: &'a str,
    segments: &'a [(String, usize)],
}

/// Writes `episodes` as a LeRobot v3 dataset at `path` (atomically: all or nothing), each
/// feature a float32 vector of the width its arrays have, in the order of the first episode.
/// With `heldout`, those episodes are held out in the split file (the rest train) and, with
/// `goal_examples` > 0, that many goal examples per segment label are drawn from them.
/// Returns the dataset's frame count.
#[pyfunction]
#[pyo3(signature = (path, episodes, fps = 30, robot_type = None, heldout = None, goal_examples = 0, seed = 0, overwrite = false))]
#[allow(clippy::too_many_arguments)]
pub fn write_dataset(
    py: Python<'_>,
    path: PathBuf,
    episodes: Vec<EpisodeArgs<'_>>,
    fps: u32,
    robot_type: Option<String>,
    heldout: Option<Vec<usize>>,
    goal_examples: usize,
    seed: u64,
    overwrite: bool,
) -> PyResult<usize> {
    let first = episodes
        .first()
        .ok_or_else(|| bad_value(format!("{}: no episodes to write", path.display())))?;
    let names: Vec<String> = first.features.iter().map(|(n, _)| n.clone()).collect();
    let mut labels: Vec<String> = Vec::new();
    let mut frames: Vec<Checked<'_>> = Vec::new();
    let mut dims: Vec<usize> = first.features.iter().map(|(_, a)| a.shape()[1]).collect();
    for (e, ep) in episodes.iter().enumerate() {
        let these: Vec<&String> = ep.features.iter().map(|(n, _)| n).collect();
        if these != names.iter().collect::<Vec<_>>() {
            return Err(bad_value(format!(
                "episode {e} has features {these:?}; episode 0 has {names:?}"
            )));
        }
        let len = ep.features[0].1.shape()[0];
        let mut columns = Vec::new();
        for ((name, a), dim) in ep.features.iter().zip(&mut dims) {
            let shape = a.shape();
            if shape[0] != len || shape[1] != *dim {
                return Err(bad_value(format!(
                    "episode {e}: {name} has shape {shape:?}; expected [{len}, {dim}]"
                )));
            }
            let values: Vec<f32> = a.as_array().iter().copied().collect();
            crate::errors::check_finite(&format!("episode {e}'s {name}"), &values, *dim)?;
            columns.push(values);
        }
        if ep.segments.first().is_some_and(|s| s.1 != 0)
            || ep.segments.windows(2).any(|w| w[0].1 >= w[1].1)
            || ep.segments.last().is_some_and(|s| s.1 >= len.max(1))
        {
            return Err(bad_value(format!(
                "episode {e}: segments {:?} must start at frame 0 and increase within its {len} frames",
                ep.segments
            )));
        }
        for (label, _) in &ep.segments {
            if !labels.contains(label) {
                labels.push(label.clone());
            }
        }
        frames.push(Checked {
            columns,
            len,
            task: &ep.task,
            segments: &ep.segments,
        });
    }
    let mut spec = DatasetSpec::new(fps);
    if let Some(r) = &robot_type {
        spec = spec.with_robot_type(r.clone());
    }
    for (name, dim) in names.iter().zip(&dims) {
        spec = spec.with_feature(FeatureSpec::float32(name.clone(), *dim));
    }
    if !labels.is_empty() {
        spec = spec.with_segment_labels(labels.clone());
    }
    let count = episodes.len();
    py.detach(|| -> anyhow::Result<usize> {
        let options = WriteOptions { overwrite };
        let mut writer = DatasetWriter::create_with(&path, spec.clone(), options)?;
        for Checked {
            columns,
            len,
            task,
            segments,
        } in &frames
        {
            let mut buf = EpisodeBuffer::with_capacity(&spec, *task, *len);
            let mut next = segments.iter().peekable();
            for t in 0..*len {
                if let Some((label, _)) = next.next_if(|s| s.1 == t) {
                    buf.begin_segment(label)?;
                }
                let row: Vec<&[f32]> = columns
                    .iter()
                    .zip(&dims)
                    .map(|(c, d)| &c[t * d..(t + 1) * d])
                    .collect();
                buf.push_frame(&row)?;
            }
            writer.add_episode(&buf)?;
        }
        let summary = writer.finish()?;
        if let Some(heldout) = &heldout {
            if let Some(bad) = heldout.iter().find(|&&e| e >= count) {
                anyhow::bail!("held-out episode {bad} is not among the {count} episodes");
            }
            let split = EpisodeSplit {
                train: (0..count).filter(|e| !heldout.contains(e)).collect(),
                heldout: heldout.clone(),
            };
            split.write(&path)?;
            if goal_examples > 0 {
                let data = Dataset::open(&path)?;
                let names: Vec<&str> = labels.iter().map(String::as_str).collect();
                GoalExamples::select(&data, heldout, &names, goal_examples, seed)?
                    .save_in(&path)?;
            }
        }
        Ok(summary.total_frames)
    })
    .map_err(failed)
}

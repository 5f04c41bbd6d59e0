//! A LeRobot v3 dataset read into numpy arrays: `disco.Dataset`.
//!
//! Vector features come whole as `frames × dim` arrays; images are decoded on request, one
//! frame range at a time, since a play dataset's PNGs decoded at once would not fit in memory.

use std::path::PathBuf;

use disco_data::{Dataset, Dtype};
use numpy::ndarray::{Array1, Array2, Array4};
use numpy::{IntoPyArray, PyArray1, PyArray2, PyArray4};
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

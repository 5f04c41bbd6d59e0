//! Named host tensors: the in-memory form of a safetensors file.
//!
//! Weights go through the host as plain `f32` vectors rather than straight into device tensors so
//! that loading can check every key and shape first and report all mismatches at once, and so
//! that one file can hold several models (policy weights and their EMA, say) under prefixes.

use std::borrow::Cow;
use std::collections::{BTreeMap, HashMap};
use std::path::Path;

use safetensors::tensor::{Dtype, SafeTensors, View};

use crate::error::WeightsError;

/// A row-major `f32` tensor on the host.
#[derive(Clone, Debug, PartialEq)]
pub struct HostTensor {
    /// The dimensions, outermost first.
    pub shape: Vec<usize>,
    /// The values, `shape.iter().product()` of them.
    pub data: Vec<f32>,
}

impl HostTensor {
    /// A tensor from its shape and values.
    ///
    /// # Panics
    /// If the number of values does not match the shape.
    pub fn new(shape: Vec<usize>, data: Vec<f32>) -> Self {
        assert_eq!(
            shape.iter().product::<usize>(),
            data.len(),
            "HostTensor: {} values for shape {shape:?}",
            data.len()
        );
        Self { shape, data }
    }
}

/// Named `f32` tensors, sorted by key (as safetensors stores them).
///
/// Tensors of other dtypes in a file are not converted; their keys are remembered so that a
/// model asking for one gets a dtype error rather than a "missing" one.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct TensorMap {
    tensors: BTreeMap<String, HostTensor>,
    other_dtypes: BTreeMap<String, String>,
}

impl TensorMap {
    /// An empty map.
    pub fn new() -> Self {
        Self::default()
    }

    /// Reads a safetensors file. Every value of its `f32` tensors must be finite: a NaN or an
    /// infinity (random bytes in the tensor data, weights of a diverged run) is
    /// [`WeightsError::NonFinite`], naming the file and the tensor, rather than a model that
    /// fails later naming neither.
    pub fn read(path: impl AsRef<Path>) -> Result<Self, WeightsError> {
        let path = path.as_ref();
        let bytes = std::fs::read(path).map_err(|source| WeightsError::Io {
            path: path.to_path_buf(),
            source,
        })?;
        let map = Self::from_bytes(&bytes).map_err(|message| WeightsError::Format {
            path: path.to_path_buf(),
            message,
        })?;
        for (key, tensor) in &map.tensors {
            if let Some((index, &value)) =
                tensor.data.iter().enumerate().find(|(_, v)| !v.is_finite())
            {
                return Err(WeightsError::NonFinite {
                    path: path.to_path_buf(),
                    key: key.clone(),
                    index,
                    value,
                });
            }
        }
        Ok(map)
    }

    /// Parses the bytes of a safetensors file.
    pub fn from_bytes(bytes: &[u8]) -> Result<Self, String> {
        let file = SafeTensors::deserialize(bytes).map_err(|e| e.to_string())?;
        let mut map = Self::new();
        for (key, view) in file.iter() {
            if view.dtype() == Dtype::F32 {
                let data = view
                    .data()
                    .chunks_exact(4)
                    .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
                    .collect();
                map.insert(key, HostTensor::new(view.shape().to_vec(), data));
            } else {
                map.other_dtypes
                    .insert(key.to_string(), format!("{:?}", view.dtype()));
            }
        }
        Ok(map)
    }

    /// Writes the `f32` tensors as a safetensors file, with optional string metadata in its
    /// header. The write is atomic ([`disco_io::write_atomic`]), so a reader never sees a
    /// half-written checkpoint.
    pub fn write(
        &self,
        path: impl AsRef<Path>,
        metadata: Option<HashMap<String, String>>,
    ) -> Result<(), WeightsError> {
        let path = path.as_ref();
        let views = self.tensors.iter().map(|(k, t)| (k.as_str(), F32View(t)));
        let bytes =
            safetensors::tensor::serialize(views, metadata).map_err(|e| WeightsError::Format {
                path: path.to_path_buf(),
                message: e.to_string(),
            })?;
        disco_io::write_atomic(path, &bytes).map_err(|e| WeightsError::Io {
            path: e.path,
            source: e.source,
        })
    }

    /// Adds or replaces a tensor.
    pub fn insert(&mut self, key: impl Into<String>, tensor: HostTensor) {
        let key = key.into();
        self.other_dtypes.remove(&key);
        self.tensors.insert(key, tensor);
    }

    /// Moves every tensor of `other` into this map, keys unchanged.
    pub fn extend(&mut self, other: TensorMap) {
        for (k, t) in other.tensors {
            self.insert(k, t);
        }
        self.other_dtypes.extend(other.other_dtypes);
    }

    /// The `f32` tensor under `key`.
    pub fn get(&self, key: &str) -> Option<&HostTensor> {
        self.tensors.get(key)
    }

    /// The dtype name of a tensor that was in the file but is not `f32`.
    pub fn other_dtype(&self, key: &str) -> Option<&str> {
        self.other_dtypes.get(key).map(String::as_str)
    }

    /// Every key, `f32` or not, in sorted order.
    pub fn keys(&self) -> impl Iterator<Item = &str> {
        let mut keys: Vec<&str> = self
            .tensors
            .keys()
            .chain(self.other_dtypes.keys())
            .map(String::as_str)
            .collect();
        keys.sort_unstable();
        keys.into_iter()
    }

    /// The `f32` tensors in key order.
    pub fn iter(&self) -> impl Iterator<Item = (&str, &HostTensor)> {
        self.tensors.iter().map(|(k, t)| (k.as_str(), t))
    }

    /// The number of `f32` tensors.
    pub fn len(&self) -> usize {
        self.tensors.len()
    }

    /// Whether there is no tensor at all.
    pub fn is_empty(&self) -> bool {
        self.tensors.is_empty() && self.other_dtypes.is_empty()
    }
}

/// Little-endian bytes of a host tensor for the safetensors writer.
struct F32View<'a>(&'a HostTensor);

impl View for F32View<'_> {
    fn dtype(&self) -> Dtype {
        Dtype::F32
    }

    fn shape(&self) -> &[usize] {
        &self.0.shape
    }

    fn data(&self) -> Cow<'_, [u8]> {
        Cow::Owned(self.0.data.iter().flat_map(|v| v.to_le_bytes()).collect())
    }

    fn data_len(&self) -> usize {
        self.0.data.len() * 4
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn non_finite_values_are_refused_naming_the_file_and_the_key() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("weights.safetensors");
        let mut map = TensorMap::new();
        map.insert("a.weight", HostTensor::new(vec![2], vec![1.0, -2.0]));
        map.insert("b.bias", HostTensor::new(vec![3], vec![0.5, f32::NAN, 1.0]));
        map.write(&path, None).unwrap();
        let err = TensorMap::read(&path).unwrap_err();
        match &err {
            WeightsError::NonFinite {
                path: p,
                key,
                index,
                value,
            } => {
                assert_eq!((p, key.as_str(), *index), (&path, "b.bias", 1));
                assert!(value.is_nan());
            }
            other => panic!("expected NonFinite, got {other:?}"),
        }
        let msg = err.to_string();
        assert!(
            msg.contains(&*path.to_string_lossy()) && msg.contains("`b.bias` is not finite"),
            "{msg}"
        );

        map.insert("b.bias", HostTensor::new(vec![1], vec![f32::NEG_INFINITY]));
        map.write(&path, None).unwrap();
        let msg = TensorMap::read(&path).unwrap_err().to_string();
        assert!(
            msg.contains("`b.bias` is not finite (-inf at index 0)"),
            "{msg}"
        );

        map.insert("b.bias", HostTensor::new(vec![1], vec![f32::MAX]));
        map.write(&path, None).unwrap();
        assert_eq!(TensorMap::read(&path).unwrap(), map);
        // Bytes in memory are parsed as they are; the check is the file loader's.
        let nan = TensorMap::from_bytes(
            &safetensors::tensor::serialize(
                [("x", F32View(&HostTensor::new(vec![1], vec![f32::NAN])))],
                None,
            )
            .unwrap(),
        )
        .unwrap();
        assert!(nan.get("x").unwrap().data[0].is_nan());
    }
}

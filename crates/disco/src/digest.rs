//! Content keys: the SHA-256 of a file, by which finished work (an evaluation cell, a teacher
//! collection) is matched to the checkpoint and goal examples it was made with, whatever path
//! they were reached by and wherever the tree was copied.

use std::path::Path;

use anyhow::{Context, Result};
use disco_nn::TensorMap;
use sha2::{Digest as _, Sha256};

/// The SHA-256 of the file at `path`, as lowercase hex.
pub fn file_digest(path: &Path) -> Result<String> {
    let bytes = std::fs::read(path).with_context(|| format!("cannot read {}", path.display()))?;
    Ok(format!("{:x}", Sha256::digest(&bytes)))
}

/// The SHA-256 of the tensors in the safetensors file at `path`, as lowercase hex: every
/// tensor's key, shape and values, in key order. Not of the file's bytes: the header's
/// metadata is a map that the writer serialises in no fixed order, so two runs that trained
/// bitwise the same weights write files that differ in their first bytes.
pub fn tensors_digest(path: &Path) -> Result<String> {
    let tensors = TensorMap::read(path)?;
    let mut hash = Sha256::new();
    for (key, tensor) in tensors.iter() {
        hash.update((key.len() as u64).to_le_bytes());
        hash.update(key.as_bytes());
        hash.update((tensor.shape.len() as u64).to_le_bytes());
        for &d in &tensor.shape {
            hash.update((d as u64).to_le_bytes());
        }
        for v in &tensor.data {
            hash.update(v.to_le_bytes());
        }
    }
    Ok(format!("{:x}", hash.finalize()))
}

#[cfg(test)]
mod tests {
    use disco_nn::HostTensor;

    use super::*;

    #[test]
    fn digest_is_sha256_of_the_bytes() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("abc");
        std::fs::write(&path, b"abc").unwrap();
        // FIPS 180-2's test vector for "abc".
        assert_eq!(
            file_digest(&path).unwrap(),
            "ba7816bf8f01cfea414140de5dae2223b00361a396177a9cb410ff61f20015ad"
        );
        let missing = dir.path().join("missing");
        assert!(tensors_digest(&missing).is_err());
        let err = file_digest(&missing).unwrap_err().to_string();
        assert!(err.contains(&missing.display().to_string()), "{err}");
    }

    #[test]
    fn tensors_digest_ignores_the_metadata_and_sees_every_value() {
        let dir = tempfile::tempdir().unwrap();
        let mut map = TensorMap::new();
        map.insert("w", HostTensor::new(vec![2, 2], vec![1.0, 2.0, 3.0, 4.0]));
        let write = |name: &str, map: &TensorMap, meta: &[(&str, &str)]| {
            let path = dir.path().join(name);
            let meta = meta
                .iter()
                .map(|(k, v)| (k.to_string(), v.to_string()))
                .collect();
            map.write(&path, Some(meta)).unwrap();
            tensors_digest(&path).unwrap()
        };
        let a = write("a", &map, &[("format", "x"), ("step", "1")]);
        assert_eq!(a, write("b", &map, &[("step", "1"), ("format", "x")]));
        map.insert("w", HostTensor::new(vec![2, 2], vec![1.0, 2.0, 3.0, 4.5]));
        assert_ne!(a, write("c", &map, &[]));
        map.insert("w", HostTensor::new(vec![4], vec![1.0, 2.0, 3.0, 4.0]));
        assert_ne!(a, write("d", &map, &[]));
    }
}

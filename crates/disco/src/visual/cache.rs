//! The patch tokens of every frame of a dataset's camera, encoded once by the frozen DINOv2 and
//! kept on disk beside the data, so that training and goal targets never run the encoder again.
//!
//! **File.** `DATASET/cache/dinov2.{camera}.safetensors`: one safetensors tensor `tokens`,
//! `[frames, patches, width]` in dataset frame order, **f16**. Its header metadata keys it to
//! the dataset (a [`fingerprint`] of `meta/info.json` and `meta/stats.json`, whose exact
//! per-channel pixel sums change with any image) and to the encoder's weights (their
//! fingerprint); a cache whose keys differ from the dataset or encoder in use is refused with a
//! one-line error naming it, never silently used or overwritten.
//!
//! **Why f16.** The tokens are final-LayerNorm outputs, `|x| ≤ √(width − 1)·max|γ| + max|β|`
//! (about 20·|γ| for width 384), far inside f16's range (65504), and f16 keeps 11 significant
//! bits, a relative rounding error ≤ 2⁻¹¹ ≈ 4.9e-4: two orders of magnitude below the error a
//! dynamics model makes predicting them, and below the difference between CPU kernels. It
//! halves the file (196 KB instead of 393 KB per 256 × 384 frame, 23 GB instead of 47 GB for
//! 120k frames) and the bytes read per training sample. Rollouts encode their frames afresh in
//! f32; the rounding is the only difference between those tokens and the cached ones.
//!
//! **Building** is resumable per episode: each encoded episode is written (atomically) as its
//! own part under `dinov2.{camera}.safetensors.parts/`, and an interrupted build keeps its
//! finished parts; when every episode is done the parts are streamed into the cache file
//! (temporary name, fsync, rename) and removed. A progress bar counts frames.

use std::collections::BTreeMap;
use std::fs::File;
use std::io::{BufWriter, Read, Write};
use std::os::unix::fs::FileExt;
use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use burn::tensor::f16;
use disco_data::{Dataset, INFO_PATH, STATS_PATH};
use disco_nn::burn;
use serde_json::{json, Value};

use super::encoder::{fingerprint_parts, PatchEncoder};
use crate::output::write_atomic;

/// The `format` value of a cache file's (and a part's) metadata.
pub const CACHE_FORMAT: &str = "disco-token-cache/1";
/// The directory (under the dataset root) that holds token caches.
pub const CACHE_DIR: &str = "cache";
/// The static camera's feature: the reference's dynamics model sees this camera only.
pub const STATIC_CAMERA: &str = "observation.images.static";
/// The tensor's name in the file.
const TENSOR: &str = "tokens";
/// Frames per encoder call while building (memory stays small; batching gains little on a CPU).
const ENCODE_BATCH: usize = 8;
/// Bytes per cached value (f16).
const VALUE_BYTES: usize = 2;

/// What a cache is keyed to.
#[derive(Clone, Debug, PartialEq, Eq)]
struct CacheKey {
    dataset: String,
    encoder: String,
    camera: String,
}

impl CacheKey {
    fn of(dataset: &Dataset, camera: &str, encoder_fingerprint: &str) -> Result<Self> {
        let read = |rel: &str| {
            let path = dataset.root().join(rel);
            std::fs::read(&path).with_context(|| format!("cannot read {}", path.display()))
        };
        let (info, stats) = (read(INFO_PATH)?, read(STATS_PATH)?);
        Ok(Self {
            dataset: fingerprint_parts(&[&info, &stats]),
            encoder: encoder_fingerprint.to_string(),
            camera: camera.to_string(),
        })
    }

    fn metadata(&self) -> BTreeMap<String, String> {
        BTreeMap::from([
            ("format".to_string(), CACHE_FORMAT.to_string()),
            ("dataset".to_string(), self.dataset.clone()),
            ("encoder".to_string(), self.encoder.clone()),
            ("camera".to_string(), self.camera.clone()),
        ])
    }

    /// Fails, in one line naming `path`, unless `metadata` carries this key.
    fn check(&self, path: &Path, metadata: &BTreeMap<String, String>) -> Result<()> {
        let get = |k: &str| metadata.get(k).map_or("(none)", String::as_str);
        if get("format") != CACHE_FORMAT {
            bail!(
                "{}: format {:?}, expected {CACHE_FORMAT:?} (not a DiSCo token cache; delete it to rebuild)",
                path.display(),
                get("format")
            );
        }
        if get("camera") != self.camera {
            bail!(
                "{}: holds tokens of {}, not {}",
                path.display(),
                get("camera"),
                self.camera
            );
        }
        if get("dataset") != self.dataset {
            bail!(
                "{} is stale: its tokens are of other data (dataset key {}) than the dataset now holds ({}); delete it to rebuild",
                path.display(),
                get("dataset"),
                self.dataset
            );
        }
        if get("encoder") != self.encoder {
            bail!(
                "{} is stale: its tokens come from other DINOv2 weights ({}) than these ({}); delete it to rebuild",
                path.display(),
                get("encoder"),
                self.encoder
            );
        }
        Ok(())
    }
}

/// A safetensors header: the metadata, the tensor's shape, where its data starts.
struct Header {
    metadata: BTreeMap<String, String>,
    shape: [usize; 3],
    data_start: u64,
}

impl Header {
    fn values(&self) -> usize {
        self.shape.iter().product()
    }

    /// Reads and checks the header of `file` (at `path`): one f16 tensor [`TENSOR`] of rank 3
    /// whose data fills the rest of the file.
    fn read(file: &mut File, path: &Path) -> Result<Self> {
        let bad = |why: &str| anyhow::anyhow!("{}: not a token cache ({why})", path.display());
        let mut len = [0u8; 8];
        file.read_exact(&mut len).map_err(|_| bad("truncated"))?;
        let len = u64::from_le_bytes(len);
        if len > 1 << 20 {
            return Err(bad("header too large"));
        }
        let mut json = vec![0u8; len as usize];
        file.read_exact(&mut json)
            .map_err(|_| bad("truncated header"))?;
        let header: Value = serde_json::from_slice(&json).map_err(|_| bad("header not JSON"))?;
        let metadata: BTreeMap<String, String> = header
            .get("__metadata__")
            .cloned()
            .map(serde_json::from_value)
            .transpose()
            .map_err(|_| bad("metadata not strings"))?
            .unwrap_or_default();
        let tensor = header
            .get(TENSOR)
            .ok_or_else(|| bad("no `tokens` tensor"))?;
        if tensor.get("dtype").and_then(Value::as_str) != Some("F16") {
            return Err(bad("`tokens` is not F16"));
        }
        let shape: Vec<usize> = tensor
            .get("shape")
            .cloned()
            .map(serde_json::from_value)
            .transpose()
            .map_err(|_| bad("bad shape"))?
            .unwrap_or_default();
        let shape: [usize; 3] = shape
            .try_into()
            .map_err(|_| bad("`tokens` is not [frames, patches, width]"))?;
        let header = Self {
            metadata,
            shape,
            data_start: 8 + len,
        };
        let bytes = (header.values() * VALUE_BYTES) as u64;
        let offsets: Option<[u64; 2]> = tensor
            .get("data_offsets")
            .cloned()
            .and_then(|v| serde_json::from_value(v).ok());
        let file_len = file.metadata()?.len();
        if offsets != Some([0, bytes]) || file_len != header.data_start + bytes {
            return Err(bad(
                "its size does not match its header: an interrupted write?",
            ));
        }
        Ok(header)
    }
}

/// Writes a cache (or part) file at `path` atomically: the safetensors header for an f16
/// tensor of `shape` with `metadata`, then `data` writes exactly its bytes.
fn write_file(
    path: &Path,
    metadata: &BTreeMap<String, String>,
    shape: [usize; 3],
    data: impl FnOnce(&mut dyn Write) -> Result<()>,
) -> Result<()> {
    let bytes = shape.iter().product::<usize>() * VALUE_BYTES;
    let header = json!({
        "__metadata__": metadata,
        TENSOR: { "dtype": "F16", "shape": shape, "data_offsets": [0, bytes] },
    });
    let mut json = serde_json::to_vec(&header)?;
    // safetensors pads the header with spaces so the data starts 8-byte aligned.
    json.resize(json.len().div_ceil(8) * 8, b' ');
    write_atomic(path, |tmp| {
        let mut out = BufWriter::new(File::create(tmp)?);
        out.write_all(&(json.len() as u64).to_le_bytes())?;
        out.write_all(&json)?;
        data(&mut out)?;
        out.flush()?;
        Ok(())
    })
}

/// Appends `values` as little-endian f16 bytes.
fn push_f16(values: &[f32], out: &mut Vec<u8>) {
    out.extend(
        values
            .iter()
            .flat_map(|&v| f16::from_f32(v).to_bits().to_le_bytes()),
    );
}

/// A dataset camera's cached patch tokens, read frame by frame from disk.
#[derive(Debug)]
pub struct TokenCache {
    path: PathBuf,
    file: File,
    data_start: u64,
    frames: usize,
    patches: usize,
    width: usize,
}

impl TokenCache {
    /// Where the cache of `camera` of the dataset at `root` lives.
    pub fn path(root: &Path, camera: &str) -> PathBuf {
        root.join(CACHE_DIR)
            .join(format!("dinov2.{camera}.safetensors"))
    }

    /// Where the finished episodes of an interrupted build are kept.
    fn parts_dir(root: &Path, camera: &str) -> PathBuf {
        let mut name = Self::path(root, camera).into_os_string();
        name.push(".parts");
        PathBuf::from(name)
    }

    /// The complete cache of `camera` built by the encoder of fingerprint `encoder`, if there
    /// is one; `None` when it is absent (perhaps partly built); an error when it is stale (other
    /// data or weights) or damaged.
    pub fn open(dataset: &Dataset, camera: &str, encoder: &str) -> Result<Option<Self>> {
        let path = Self::path(dataset.root(), camera);
        if !path.exists() {
            return Ok(None);
        }
        let key = CacheKey::of(dataset, camera, encoder)?;
        let mut file =
            File::open(&path).with_context(|| format!("cannot open {}", path.display()))?;
        let header = Header::read(&mut file, &path)?;
        key.check(&path, &header.metadata)?;
        let [frames, patches, width] = header.shape;
        if frames != dataset.num_frames() {
            bail!(
                "{}: {frames} frames of tokens for a dataset of {}; delete it to rebuild",
                path.display(),
                dataset.num_frames()
            );
        }
        Ok(Some(Self {
            path,
            file,
            data_start: header.data_start,
            frames,
            patches,
            width,
        }))
    }

    /// The cache of `camera`, built with `encoder` first if there is none yet (resuming an
    /// interrupted build). The encoder runs only for frames not cached yet.
    pub fn open_or_build(dataset: &Dataset, camera: &str, encoder: &PatchEncoder) -> Result<Self> {
        match Self::open(dataset, camera, encoder.fingerprint())? {
            Some(cache) => Ok(cache),
            None => Self::build(dataset, camera, encoder),
        }
    }

    /// Encodes every frame of `camera` with `encoder` (episodes already in the parts directory
    /// are kept) and writes the cache; see the [module docs](self).
    fn build(dataset: &Dataset, camera: &str, encoder: &PatchEncoder) -> Result<Self> {
        let (height, width) = camera_size(dataset, camera)?;
        let key = CacheKey::of(dataset, camera, encoder.fingerprint())?;
        let root = dataset.root();
        let parts_dir = Self::parts_dir(root, camera);
        std::fs::create_dir_all(&parts_dir)
            .with_context(|| format!("cannot create {}", parts_dir.display()))?;
        let (p, w) = (encoder.patches(), encoder.width());
        let pb = crate::progress::Progress::new(dataset.num_frames() as u64, "frames");
        pb.set_message(&format!("DINOv2 tokens of {camera}"));
        let mut parts = Vec::with_capacity(dataset.num_episodes());
        for (e, episode) in dataset.episodes().iter().enumerate() {
            let frames = episode.frames();
            let part = parts_dir.join(format!("episode-{e:06}.safetensors"));
            let mut metadata = key.metadata();
            metadata.insert("first_frame".into(), frames.start.to_string());
            let shape = [frames.len(), p, w];
            if part.exists() {
                let header = Header::read(&mut File::open(&part)?, &part)?;
                key.check(&part, &header.metadata)?;
                if header.shape != shape || header.metadata != metadata {
                    bail!(
                        "{}: holds another episode's tokens; delete {} to rebuild",
                        part.display(),
                        parts_dir.display()
                    );
                }
                pb.inc(frames.len() as u64);
            } else {
                let mut bytes = Vec::with_capacity(frames.len() * p * w * VALUE_BYTES);
                for start in frames.clone().step_by(ENCODE_BATCH) {
                    let end = (start + ENCODE_BATCH).min(frames.end);
                    let images = dataset.images(camera, start..end)?;
                    let rgb: Vec<&[u8]> = images.iter().map(|i| i.rgb.as_slice()).collect();
                    let tokens: Vec<f32> = encoder
                        .encode(&rgb, height, width)
                        .into_data()
                        .try_into_vec_as()
                        .expect("f32 tokens");
                    push_f16(&tokens, &mut bytes);
                    pb.inc((end - start) as u64);
                }
                write_file(&part, &metadata, shape, |out| Ok(out.write_all(&bytes)?))?;
            }
            parts.push(part);
        }
        let path = Self::path(root, camera);
        let shape = [dataset.num_frames(), p, w];
        write_file(&path, &key.metadata(), shape, |out| {
            for part in &parts {
                let mut file = File::open(part)?;
                let header = Header::read(&mut file, part)?;
                let copied = std::io::copy(&mut file, out)?;
                if copied != (header.values() * VALUE_BYTES) as u64 {
                    bail!("{}: changed while being merged", part.display());
                }
            }
            Ok(())
        })?;
        std::fs::remove_dir_all(&parts_dir)
            .with_context(|| format!("cannot remove {}", parts_dir.display()))?;
        drop(pb);
        Self::open(dataset, camera, encoder.fingerprint())?
            .with_context(|| format!("{} vanished after it was written", path.display()))
    }

    /// The cache file.
    pub fn file_path(&self) -> &Path {
        &self.path
    }

    /// Frames cached (the dataset's).
    pub fn frames(&self) -> usize {
        self.frames
    }

    /// Patch tokens per frame.
    pub fn patches(&self) -> usize {
        self.patches
    }

    /// Token width.
    pub fn width(&self) -> usize {
        self.width
    }

    /// Appends frame `frame`'s `patches × width` tokens to `out` as f32, reading through
    /// `scratch` (reused: no allocation once it has grown).
    ///
    /// # Panics
    /// If `frame` is out of range.
    pub fn read_frame(
        &self,
        frame: usize,
        out: &mut Vec<f32>,
        scratch: &mut Vec<u8>,
    ) -> Result<()> {
        assert!(
            frame < self.frames,
            "frame {frame} of a cache of {} frames",
            self.frames
        );
        let n = self.patches * self.width;
        scratch.resize(n * VALUE_BYTES, 0);
        let offset = self.data_start + (frame * n * VALUE_BYTES) as u64;
        self.file
            .read_exact_at(scratch, offset)
            .with_context(|| format!("reading frame {frame} of {}", self.path.display()))?;
        out.extend(
            scratch
                .chunks_exact(VALUE_BYTES)
                .map(|b| f16::from_bits(u16::from_le_bytes([b[0], b[1]])).to_f32()),
        );
        Ok(())
    }
}

/// The `(height, width)` of the image feature `camera`, or an error saying how to record it.
pub fn camera_size(dataset: &Dataset, camera: &str) -> Result<(usize, usize)> {
    let size = dataset
        .spec()
        .feature(camera)
        .and_then(|f| f.image_size())
        .with_context(|| {
            format!(
                "{} has no image feature {camera}: record it with `disco play --camera static`",
                dataset.root().display()
            )
        })?;
    Ok((size.height, size.width))
}

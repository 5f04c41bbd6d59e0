//! An episode being recorded, frame by frame, before it is handed to the writer.
//!
//! Values go straight into one growing `Vec` per feature (row-major `[frame, dim]`), so pushing
//! a frame allocates nothing beyond amortised `Vec` growth; [`EpisodeBuffer::reset`] keeps the
//! capacity for the next episode. Everything is validated on push, so a buffer that exists is
//! always writable and a rejected frame leaves the buffer as it was.
//!
//! Images are PNG-encoded on push (in the caller's thread, so episodes recorded in parallel
//! encode in parallel) and kept encoded, with the exact pixel sums their statistics need.

use std::ops::Range;

use crate::error::{DataError, Result};
use crate::image::{decode_png, encode_png, ImageSize, ImageView, PixelSums, RgbImage};
use crate::spec::{DatasetSpec, Dtype};

/// The frames of one image feature: PNG files back to back, and their pixel sums.
#[derive(Clone, Debug, Default)]
pub(crate) struct ImageColumn {
    pub bytes: Vec<u8>,
    /// `bytes[ends[i - 1]..ends[i]]` is frame `i` (`ends[-1]` = 0).
    pub ends: Vec<usize>,
    pub sums: PixelSums,
}

impl ImageColumn {
    pub fn png(&self, frame: usize) -> Option<&[u8]> {
        let end = *self.ends.get(frame)?;
        let start = if frame == 0 { 0 } else { self.ends[frame - 1] };
        Some(&self.bytes[start..end])
    }

    /// Appends an already encoded frame whose decoded pixels are `rgb`.
    pub fn push_png(&mut self, png: &[u8], rgb: &[u8]) {
        self.bytes.extend_from_slice(png);
        self.ends.push(self.bytes.len());
        self.sums.add(rgb);
    }

    fn clear(&mut self) {
        self.bytes.clear();
        self.ends.clear();
        self.sums = PixelSums::default();
    }
}

/// A contiguous run of frames with one behaviour label, local to its episode.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(crate) struct SegmentRun {
    pub start: usize,
    pub label: usize,
}

/// Frames of one episode, stored column-wise per feature.
#[derive(Clone, Debug)]
pub struct EpisodeBuffer {
    pub(crate) spec: DatasetSpec,
    pub(crate) task: String,
    pub(crate) len: usize,
    pub(crate) f32_cols: Vec<Vec<f32>>,
    pub(crate) i64_cols: Vec<Vec<i64>>,
    pub(crate) images: Vec<ImageColumn>,
    f32_dims: Vec<usize>,
    i64_dims: Vec<usize>,
    image_sizes: Vec<ImageSize>,
    pub(crate) segments: Vec<SegmentRun>,
}

impl EpisodeBuffer {
    /// An empty episode of `task` for datasets with this spec.
    pub fn new(spec: &DatasetSpec, task: impl Into<String>) -> Self {
        Self::with_capacity(spec, task, 0)
    }

    /// Like [`EpisodeBuffer::new`], with room for `frames` frames already reserved.
    pub fn with_capacity(spec: &DatasetSpec, task: impl Into<String>, frames: usize) -> Self {
        let f32_dims: Vec<usize> = spec.features_of(Dtype::Float32).map(|f| f.dim).collect();
        let i64_dims: Vec<usize> = spec.features_of(Dtype::Int64).map(|f| f.dim).collect();
        let image_sizes: Vec<ImageSize> = spec
            .features_of(Dtype::Image)
            .filter_map(|f| f.image)
            .collect();
        EpisodeBuffer {
            spec: spec.clone(),
            task: task.into(),
            len: 0,
            f32_cols: f32_dims
                .iter()
                .map(|d| Vec::with_capacity(d * frames))
                .collect(),
            i64_cols: i64_dims
                .iter()
                .map(|d| Vec::with_capacity(d * frames))
                .collect(),
            images: image_sizes
                .iter()
                .map(|_| ImageColumn {
                    ends: Vec::with_capacity(frames),
                    ..ImageColumn::default()
                })
                .collect(),
            f32_dims,
            i64_dims,
            image_sizes,
            segments: Vec::new(),
        }
    }

    /// Empties the buffer for a new episode of `task`, keeping its allocations.
    pub fn reset(&mut self, task: impl Into<String>) {
        self.task = task.into();
        self.len = 0;
        self.f32_cols.iter_mut().for_each(Vec::clear);
        self.i64_cols.iter_mut().for_each(Vec::clear);
        self.images.iter_mut().for_each(ImageColumn::clear);
        self.segments.clear();
    }

    /// Starts a behaviour segment: frames pushed from now on carry `label` until the next call.
    ///
    /// Calling it twice with no frame in between relabels the empty segment instead of
    /// creating a zero-length one.
    pub fn begin_segment(&mut self, label: &str) -> Result<()> {
        let Some(labels) = &self.spec.segment_labels else {
            return Err(DataError::Episode(format!(
                "segment '{label}' begun, but the spec declares no segment labels"
            )));
        };
        let Some(index) = labels.iter().position(|l| l == label) else {
            return Err(DataError::Episode(format!(
                "unknown segment label '{label}' (known: {})",
                labels.join(", ")
            )));
        };
        match self.segments.last_mut() {
            Some(last) if last.start == self.len => last.label = index,
            _ => self.segments.push(SegmentRun {
                start: self.len,
                label: index,
            }),
        }
        Ok(())
    }

    /// Appends a frame to a spec with only `float32` features: one slice per feature, in
    /// declaration order.
    pub fn push_frame(&mut self, values: &[&[f32]]) -> Result<()> {
        self.push_frame_with_images(values, &[], &[])
    }

    /// Appends a frame: `floats` has one slice per `float32` feature and `ints` one per `int64`
    /// feature, each group in declaration order (see [`DatasetSpec::slot`]).
    ///
    /// Non-finite floats are rejected: one NaN would poison every statistic and normaliser
    /// computed from the dataset.
    pub fn push_frame_with(&mut self, floats: &[&[f32]], ints: &[&[i64]]) -> Result<()> {
        self.push_frame_with_images(floats, ints, &[])
    }

    /// Appends a frame with images: as [`EpisodeBuffer::push_frame_with`], plus one image per
    /// image feature in declaration order, of exactly the declared size. The images are
    /// PNG-encoded here.
    pub fn push_frame_with_images(
        &mut self,
        floats: &[&[f32]],
        ints: &[&[i64]],
        images: &[ImageView<'_>],
    ) -> Result<()> {
        let frame = self.len;
        if floats.len() != self.f32_dims.len()
            || ints.len() != self.i64_dims.len()
            || images.len() != self.image_sizes.len()
        {
            let image_names: Vec<&str> = self
                .spec
                .features_of(Dtype::Image)
                .map(|f| f.name.as_str())
                .collect();
            return Err(DataError::Episode(format!(
                "frame {frame}: got {} float32, {} int64 and {} image features, the spec declares {}, {} and {}{}",
                floats.len(),
                ints.len(),
                images.len(),
                self.f32_dims.len(),
                self.i64_dims.len(),
                self.image_sizes.len(),
                if image_names.is_empty() {
                    String::new()
                } else {
                    format!(" ({}; push them with push_frame_with_images)", image_names.join(", "))
                }
            )));
        }
        let name = |dtype: Dtype, slot: usize| {
            self.spec
                .features_of(dtype)
                .nth(slot)
                .map_or("?", |f| f.name.as_str())
        };
        for (slot, (v, &dim)) in floats.iter().zip(&self.f32_dims).enumerate() {
            if v.len() != dim {
                let name = name(Dtype::Float32, slot);
                return Err(DataError::Episode(format!(
                    "frame {frame}: feature '{name}' has {} values, expected {dim}",
                    v.len()
                )));
            }
            if let Some(d) = v.iter().position(|x| !x.is_finite()) {
                let name = name(Dtype::Float32, slot);
                return Err(DataError::Episode(format!(
                    "frame {frame}: feature '{name}'[{d}] is {} (values must be finite)",
                    v[d]
                )));
            }
        }
        for (slot, (v, &dim)) in ints.iter().zip(&self.i64_dims).enumerate() {
            if v.len() != dim {
                let name = name(Dtype::Int64, slot);
                return Err(DataError::Episode(format!(
                    "frame {frame}: feature '{name}' has {} values, expected {dim}",
                    v.len()
                )));
            }
        }
        for (slot, (img, size)) in images.iter().zip(&self.image_sizes).enumerate() {
            let name = name(Dtype::Image, slot);
            if (img.width, img.height) != (size.width, size.height) {
                return Err(DataError::Episode(format!(
                    "frame {frame}: image feature '{name}' is {}×{} (width×height), the spec declares {size}",
                    img.width, img.height
                )));
            }
            if img.rgb.len() != img.width * img.height * 3 {
                return Err(DataError::Episode(format!(
                    "frame {frame}: image feature '{name}' has {} bytes, {}×{} RGB needs {}",
                    img.rgb.len(),
                    img.width,
                    img.height,
                    img.width * img.height * 3
                )));
            }
        }
        if self.spec.segment_labels.is_some() && self.segments.is_empty() {
            return Err(DataError::Episode(format!(
                "frame {frame}: no segment begun (call begin_segment before the first frame)"
            )));
        }
        // Encode every image first; a failure truncates them back to the last whole frame.
        let failed =
            self.images
                .iter_mut()
                .zip(images)
                .enumerate()
                .find_map(|(slot, (col, img))| {
                    encode_png(*img, &mut col.bytes).err().map(|e| (slot, e))
                });
        if let Some((slot, e)) = failed {
            for col in &mut self.images {
                col.bytes.truncate(col.ends.last().copied().unwrap_or(0));
            }
            let name = name(Dtype::Image, slot);
            return Err(DataError::Episode(format!(
                "frame {frame}: image feature '{name}': PNG encoding failed: {e}"
            )));
        }
        for (col, img) in self.images.iter_mut().zip(images) {
            col.ends.push(col.bytes.len());
            col.sums.add(img.rgb);
        }
        for (col, v) in self.f32_cols.iter_mut().zip(floats) {
            col.extend_from_slice(v);
        }
        for (col, v) in self.i64_cols.iter_mut().zip(ints) {
            col.extend_from_slice(v);
        }
        self.len += 1;
        Ok(())
    }

    /// Number of frames.
    pub fn len(&self) -> usize {
        self.len
    }

    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    /// The episode's task string.
    pub fn task(&self) -> &str {
        &self.task
    }

    /// The spec this buffer was made for.
    pub fn spec(&self) -> &DatasetSpec {
        &self.spec
    }

    /// All values of a `float32` feature, row-major `[frame, dim]`.
    pub fn f32_feature(&self, name: &str) -> Option<&[f32]> {
        self.spec
            .slot(name, Dtype::Float32)
            .map(|s| self.f32_cols[s].as_slice())
    }

    /// All values of an `int64` feature, row-major `[frame, dim]`.
    pub fn i64_feature(&self, name: &str) -> Option<&[i64]> {
        self.spec
            .slot(name, Dtype::Int64)
            .map(|s| self.i64_cols[s].as_slice())
    }

    /// The PNG file of frame `frame` of an image feature.
    pub fn image_png(&self, name: &str, frame: usize) -> Option<&[u8]> {
        let slot = self.spec.slot(name, Dtype::Image)?;
        self.images[slot].png(frame)
    }

    /// Frame `frame` of an image feature, decoded.
    pub fn image(&self, name: &str, frame: usize) -> Result<RgbImage> {
        let png = self.image_png(name, frame).ok_or_else(|| {
            DataError::Argument(format!(
                "no image feature '{name}' or no frame {frame} (the episode has {})",
                self.len
            ))
        })?;
        decode_png(png)
            .map_err(|e| DataError::Episode(format!("frame {frame}: image feature '{name}': {e}")))
    }

    /// Behaviour segments as `(label index, frame range)`, local to the episode, in order.
    pub fn segments(&self) -> impl Iterator<Item = (usize, Range<usize>)> + '_ {
        self.segments.iter().enumerate().filter_map(move |(i, s)| {
            let end = self.segments.get(i + 1).map_or(self.len, |n| n.start);
            (end > s.start).then_some((s.label, s.start..end))
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::spec::FeatureSpec;

    fn spec() -> DatasetSpec {
        DatasetSpec::new(30)
            .with_feature(FeatureSpec::float32("a", 2))
            .with_feature(FeatureSpec::int64("k", 1))
            .with_segment_labels(["x", "y"])
    }

    #[test]
    fn rejected_frames_leave_buffer_unchanged() {
        let mut b = EpisodeBuffer::new(&spec(), "t");
        assert!(
            b.push_frame_with(&[&[1.0, 2.0]], &[&[0]]).is_err(),
            "no segment yet"
        );
        b.begin_segment("x").unwrap();
        b.push_frame_with(&[&[1.0, 2.0]], &[&[0]]).unwrap();
        let err = b
            .push_frame_with(&[&[1.0, f32::NAN]], &[&[0]])
            .unwrap_err()
            .to_string();
        assert!(err.contains("'a'[1]"), "{err}");
        assert!(b.push_frame_with(&[&[1.0]], &[&[0]]).is_err());
        assert!(b.push_frame_with(&[&[1.0, 2.0]], &[]).is_err());
        assert!(b.begin_segment("nope").is_err());
        assert_eq!(b.len(), 1);
        assert_eq!(b.f32_feature("a").unwrap(), &[1.0, 2.0]);
    }

    #[test]
    fn segments_skip_relabelled_empty_runs() {
        let mut b = EpisodeBuffer::new(&spec(), "t");
        b.begin_segment("x").unwrap();
        b.begin_segment("y").unwrap(); // relabels the empty first segment
        for _ in 0..3 {
            b.push_frame_with(&[&[0.0, 0.0]], &[&[1]]).unwrap();
        }
        b.begin_segment("x").unwrap();
        b.push_frame_with(&[&[0.0, 0.0]], &[&[1]]).unwrap();
        let segs: Vec<_> = b.segments().collect();
        assert_eq!(segs, vec![(1, 0..3), (0, 3..4)]);
    }
}

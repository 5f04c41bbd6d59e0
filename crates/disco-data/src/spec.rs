//! What a dataset holds: its per-frame features, frame rate and behaviour-label vocabulary.
//!
//! The spec is declared by the caller (the simulator's play-data collector, the teacher
//! collector, ...) rather than fixed here, because later stages add features (camera images,
//! the index of the action chunk an action came from) without this crate having to know them.
//! A spec round-trips through `meta/info.json`, so a dataset on disk describes itself.

use crate::error::{DataError, Result};
use crate::image::ImageSize;

/// LeRobot's columns that every frame carries, in the order LeRobot lists them.
pub const TIMESTAMP: &str = "timestamp";
pub const FRAME_INDEX: &str = "frame_index";
pub const EPISODE_INDEX: &str = "episode_index";
pub const INDEX: &str = "index";
pub const TASK_INDEX: &str = "task_index";

/// DiSCo's behaviour-segment columns (present when the spec declares segment labels).
///
/// `segment_index` is a dataset-global segment id (0, 1, 2, ... in write order; a segment never
/// spans two episodes). `segment_label` is an int64 index into the label vocabulary, which is
/// stored in `meta/info.json` under `features.segment_label.info.labels`. An integer column (rather
/// than a string per frame) keeps the label ids stable across datasets that share a vocabulary,
/// and LeRobot loads it like any other int64 feature.
pub const SEGMENT_INDEX: &str = "segment_index";
pub const SEGMENT_LABEL: &str = "segment_label";

/// Conventional DiSCo feature names (the caller still declares their shapes).
pub const OBS_STATE: &str = "observation.state";
pub const OBS_ENV_STATE: &str = "observation.environment_state";
pub const ACTION: &str = "action";

/// Column names the writer fills itself; a declared feature may not use them.
pub const RESERVED_NAMES: [&str; 7] = [
    TIMESTAMP,
    FRAME_INDEX,
    EPISODE_INDEX,
    INDEX,
    TASK_INDEX,
    SEGMENT_INDEX,
    SEGMENT_LABEL,
];

/// Element type of a declared feature: fixed-length 1-D vectors, or RGB images.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
#[non_exhaustive]
pub enum Dtype {
    /// `float32` vectors: observations, actions.
    Float32,
    /// `int64` vectors: indices such as the action chunk a step came from.
    Int64,
    /// 8-bit RGB camera images, PNG-encoded in the data files (LeRobot's `image` dtype).
    Image,
}

impl Dtype {
    /// The dtype string LeRobot uses in `info.json`.
    pub fn as_str(self) -> &'static str {
        match self {
            Dtype::Float32 => "float32",
            Dtype::Int64 => "int64",
            Dtype::Image => "image",
        }
    }

    pub(crate) fn parse(s: &str) -> Option<Dtype> {
        match s {
            "float32" => Some(Dtype::Float32),
            "int64" => Some(Dtype::Int64),
            "image" => Some(Dtype::Image),
            _ => None,
        }
    }
}

/// One per-frame feature: a named, fixed-length vector, or an RGB image.
///
/// On disk a vector feature of length 1 is a plain scalar column and a longer one a
/// `FixedSizeList<dtype>` column: that is how LeRobot (via HF `datasets`) maps shapes `[1]` and
/// `[n]`, so the files load there without a cast. An image feature is LeRobot's
/// `{"dtype": "image", "shape": [H, W, 3], "names": ["height", "width", "channels"]}`, stored as
/// a `struct<bytes: binary, path: string>` column of PNG files (HF `datasets.Image()`).
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct FeatureSpec {
    pub name: String,
    pub dtype: Dtype,
    /// Number of values per frame (`shape = [dim]` in `info.json`; `H·W·3` for an image).
    pub dim: usize,
    /// Optional per-dimension names (`names` in `info.json`); length must equal `dim`. Images
    /// take none (their `names` are LeRobot's axis names, written by the crate).
    pub names: Option<Vec<String>>,
    /// The image size, for (and only for) [`Dtype::Image`] features.
    pub image: Option<ImageSize>,
}

impl FeatureSpec {
    /// A `float32` vector feature of length `dim`.
    pub fn float32(name: impl Into<String>, dim: usize) -> Self {
        FeatureSpec {
            name: name.into(),
            dtype: Dtype::Float32,
            dim,
            names: None,
            image: None,
        }
    }

    /// An `int64` vector feature of length `dim`.
    pub fn int64(name: impl Into<String>, dim: usize) -> Self {
        FeatureSpec {
            name: name.into(),
            dtype: Dtype::Int64,
            dim,
            names: None,
            image: None,
        }
    }

    /// An RGB image feature of `height` × `width` pixels (e.g. `observation.images.static`).
    pub fn image(name: impl Into<String>, height: usize, width: usize) -> Self {
        FeatureSpec {
            name: name.into(),
            dtype: Dtype::Image,
            dim: height * width * 3,
            names: None,
            image: Some(ImageSize { height, width }),
        }
    }

    /// The image size of an image feature.
    pub fn image_size(&self) -> Option<ImageSize> {
        self.image
    }

    /// Number of entries of each statistic: 3 channels for images, `dim` otherwise.
    pub(crate) fn stats_dim(&self) -> usize {
        if self.dtype == Dtype::Image {
            3
        } else {
            self.dim
        }
    }

    /// Names for each dimension (e.g. joint names), written to `info.json`.
    pub fn with_names<S: Into<String>>(mut self, names: impl IntoIterator<Item = S>) -> Self {
        self.names = Some(names.into_iter().map(Into::into).collect());
        self
    }
}

/// Everything a writer needs to know before the first frame.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct DatasetSpec {
    /// Frames per second; `timestamp = frame_index / fps`.
    pub fps: u32,
    /// `robot_type` in `info.json`.
    pub robot_type: Option<String>,
    /// Declared features, in column order.
    pub features: Vec<FeatureSpec>,
    /// Behaviour-label vocabulary; `Some` adds the `segment_index`/`segment_label` columns and
    /// makes every frame belong to a labelled segment.
    pub segment_labels: Option<Vec<String>>,
    /// Files per chunk directory (LeRobot default 1000).
    pub chunks_size: usize,
    /// A data file is closed and a new one started once it would grow past this size.
    pub data_files_size_in_mb: u64,
    /// Recorded in `info.json` for LeRobot; no videos are written yet.
    pub video_files_size_in_mb: u64,
}

impl DatasetSpec {
    /// An empty spec at `fps` frames per second with LeRobot's default file sizes.
    pub fn new(fps: u32) -> Self {
        DatasetSpec {
            fps,
            robot_type: None,
            features: Vec::new(),
            segment_labels: None,
            chunks_size: 1000,
            data_files_size_in_mb: 100,
            video_files_size_in_mb: 200,
        }
    }

    pub fn with_robot_type(mut self, robot_type: impl Into<String>) -> Self {
        self.robot_type = Some(robot_type.into());
        self
    }

    pub fn with_feature(mut self, feature: FeatureSpec) -> Self {
        self.features.push(feature);
        self
    }

    pub fn with_segment_labels<S: Into<String>>(
        mut self,
        labels: impl IntoIterator<Item = S>,
    ) -> Self {
        self.segment_labels = Some(labels.into_iter().map(Into::into).collect());
        self
    }

    pub fn with_data_files_size_in_mb(mut self, mb: u64) -> Self {
        self.data_files_size_in_mb = mb;
        self
    }

    /// Checks the spec is writable: positive fps, unique non-reserved feature names without
    /// '/', positive dims, `names` of the right length, unique non-empty labels.
    pub fn validate(&self) -> Result<()> {
        if self.fps == 0 {
            return Err(DataError::Spec("fps must be positive".into()));
        }
        if self.chunks_size == 0 || self.data_files_size_in_mb == 0 {
            return Err(DataError::Spec(
                "chunks_size and data_files_size_in_mb must be positive".into(),
            ));
        }
        for (i, f) in self.features.iter().enumerate() {
            if f.name.is_empty() {
                return Err(DataError::Spec(format!("feature #{i} has an empty name")));
            }
            // LeRobot flattens per-episode stats to `stats/<feature>/<stat>`, so '/' is banned.
            if f.name.contains('/') {
                return Err(DataError::Spec(format!(
                    "feature name '{}' contains '/'",
                    f.name
                )));
            }
            if RESERVED_NAMES.contains(&f.name.as_str()) {
                return Err(DataError::Spec(format!(
                    "feature name '{}' is reserved (the writer fills it)",
                    f.name
                )));
            }
            if self.features[..i].iter().any(|g| g.name == f.name) {
                return Err(DataError::Spec(format!(
                    "feature '{}' is declared twice",
                    f.name
                )));
            }
            if f.dim == 0 {
                return Err(DataError::Spec(format!("feature '{}' has dim 0", f.name)));
            }
            match (f.dtype, f.image) {
                (Dtype::Image, Some(size)) => {
                    if size.height * size.width * 3 != f.dim {
                        return Err(DataError::Spec(format!(
                            "image feature '{}' is {size} but has dim {} (expected {})",
                            f.name,
                            f.dim,
                            size.height * size.width * 3
                        )));
                    }
                    if f.names.is_some() {
                        return Err(DataError::Spec(format!(
                            "image feature '{}' takes no per-dimension names",
                            f.name
                        )));
                    }
                }
                (Dtype::Image, None) => {
                    return Err(DataError::Spec(format!(
                        "image feature '{}' has no image size",
                        f.name
                    )))
                }
                (_, Some(_)) => {
                    return Err(DataError::Spec(format!(
                        "{} feature '{}' has an image size",
                        f.dtype.as_str(),
                        f.name
                    )))
                }
                (_, None) => {}
            }
            if let Some(names) = &f.names {
                if names.len() != f.dim {
                    return Err(DataError::Spec(format!(
                        "feature '{}' has {} names for dim {}",
                        f.name,
                        names.len(),
                        f.dim
                    )));
                }
            }
        }
        if let Some(labels) = &self.segment_labels {
            if labels.is_empty() {
                return Err(DataError::Spec("segment_labels is empty".into()));
            }
            for (i, l) in labels.iter().enumerate() {
                if l.is_empty() {
                    return Err(DataError::Spec(format!("segment label #{i} is empty")));
                }
                if labels[..i].contains(l) {
                    return Err(DataError::Spec(format!(
                        "segment label '{l}' is listed twice"
                    )));
                }
            }
        }
        Ok(())
    }

    /// The declared feature called `name`.
    pub fn feature(&self, name: &str) -> Option<&FeatureSpec> {
        self.features.iter().find(|f| f.name == name)
    }

    /// Position of `name` among the declared features of dtype `dtype` (the order in which
    /// [`crate::EpisodeBuffer::push_frame_with_images`] takes their values).
    pub fn slot(&self, name: &str, dtype: Dtype) -> Option<usize> {
        self.features
            .iter()
            .filter(|f| f.dtype == dtype)
            .position(|f| f.name == name)
    }

    /// Index of a behaviour label in the vocabulary.
    pub fn label_index(&self, label: &str) -> Option<usize> {
        self.segment_labels
            .as_ref()?
            .iter()
            .position(|l| l == label)
    }

    pub(crate) fn features_of(&self, dtype: Dtype) -> impl Iterator<Item = &FeatureSpec> {
        self.features.iter().filter(move |f| f.dtype == dtype)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn validate_rejects_bad_specs() {
        let ok = DatasetSpec::new(30).with_feature(FeatureSpec::float32("action", 7));
        assert!(ok.validate().is_ok());
        let cases = [
            ok.clone().with_feature(FeatureSpec::float32("action", 3)),
            ok.clone().with_feature(FeatureSpec::float32("index", 1)),
            ok.clone().with_feature(FeatureSpec::float32("a/b", 1)),
            ok.clone().with_feature(FeatureSpec::float32("x", 0)),
            ok.clone()
                .with_feature(FeatureSpec::float32("x", 2).with_names(["a"])),
            ok.clone().with_segment_labels(["a", "a"]),
            ok.clone().with_segment_labels(Vec::<String>::new()),
            ok.clone().with_feature(FeatureSpec::image("cam", 0, 4)),
            ok.clone()
                .with_feature(FeatureSpec::image("cam", 2, 2).with_names(["h", "w", "c"])),
            ok.clone().with_feature(FeatureSpec {
                dim: 5,
                ..FeatureSpec::image("cam", 2, 2)
            }),
            ok.clone().with_feature(FeatureSpec {
                image: None,
                ..FeatureSpec::image("cam", 2, 2)
            }),
            ok.clone().with_feature(FeatureSpec {
                image: FeatureSpec::image("cam", 2, 2).image,
                ..FeatureSpec::float32("x", 12)
            }),
            DatasetSpec::new(0),
        ];
        for spec in cases {
            assert!(
                matches!(spec.validate(), Err(DataError::Spec(_))),
                "{spec:?}"
            );
        }
    }

    #[test]
    fn slots_count_within_dtype() {
        let spec = DatasetSpec::new(30)
            .with_feature(FeatureSpec::float32("a", 2))
            .with_feature(FeatureSpec::int64("chunk", 1))
            .with_feature(FeatureSpec::float32("b", 3));
        assert_eq!(spec.slot("b", Dtype::Float32), Some(1));
        assert_eq!(spec.slot("chunk", Dtype::Int64), Some(0));
        assert_eq!(spec.slot("chunk", Dtype::Float32), None);
        let spec = spec.with_feature(FeatureSpec::image("cam", 4, 6));
        assert_eq!(spec.slot("cam", Dtype::Image), Some(0));
        assert_eq!(spec.slot("b", Dtype::Float32), Some(1));
        assert_eq!(spec.feature("cam").unwrap().dim, 72);
    }
}

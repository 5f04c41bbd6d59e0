//! `meta/info.json`: LeRobot's `DatasetInfo`, and its translation to and from a [`DatasetSpec`].
//!
//! Keys are written in LeRobot's order and features in declaration order (serde_json's map
//! would sort them, so features go through a small ordered map). Reading ignores keys this
//! crate does not use, so LeRobot-written v3.0 datasets parse too.

use std::collections::BTreeMap;
use std::fmt;
use std::path::Path;

use serde::de::{MapAccess, Visitor};
use serde::ser::SerializeMap;
use serde::{Deserialize, Deserializer, Serialize, Serializer};
use serde_json::Value;

use crate::error::{DataError, Result};
use crate::spec::{
    DatasetSpec, Dtype, FeatureSpec, EPISODE_INDEX, FRAME_INDEX, INDEX, SEGMENT_INDEX,
    SEGMENT_LABEL, TASK_INDEX, TIMESTAMP,
};

pub const CODEBASE_VERSION: &str = "v3.0";
pub const DEFAULT_DATA_PATH: &str = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet";
pub const INFO_PATH: &str = "meta/info.json";
pub const STATS_PATH: &str = "meta/stats.json";
pub const TASKS_PATH: &str = "meta/tasks.parquet";
pub const EPISODES_DIR: &str = "meta/episodes";
pub const EPISODES_PATH: &str =
    "meta/episodes/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet";

/// One entry of `features`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub(crate) struct FeatureJson {
    pub dtype: String,
    pub shape: Vec<usize>,
    /// A list of per-dimension names, `null`, or (in some LeRobot datasets) a dict; kept raw.
    #[serde(default)]
    pub names: Value,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub info: Option<Value>,
}

/// `features`, in file order.
#[derive(Clone, Debug, Default, PartialEq)]
pub(crate) struct Features(pub Vec<(String, FeatureJson)>);

impl Serialize for Features {
    fn serialize<S: Serializer>(&self, s: S) -> std::result::Result<S::Ok, S::Error> {
        let mut m = s.serialize_map(Some(self.0.len()))?;
        for (k, v) in &self.0 {
            m.serialize_entry(k, v)?;
        }
        m.end()
    }
}

impl<'de> Deserialize<'de> for Features {
    fn deserialize<D: Deserializer<'de>>(d: D) -> std::result::Result<Self, D::Error> {
        struct V;
        impl<'de> Visitor<'de> for V {
            type Value = Features;
            fn expecting(&self, f: &mut fmt::Formatter) -> fmt::Result {
                f.write_str("a map of feature name to {dtype, shape, names}")
            }
            fn visit_map<A: MapAccess<'de>>(
                self,
                mut map: A,
            ) -> std::result::Result<Features, A::Error> {
                let mut out = Vec::new();
                while let Some((k, v)) = map.next_entry::<String, FeatureJson>()? {
                    out.push((k, v));
                }
                Ok(Features(out))
            }
        }
        d.deserialize_map(V)
    }
}

impl Features {
    pub fn get(&self, name: &str) -> Option<&FeatureJson> {
        self.0.iter().find(|(k, _)| k == name).map(|(_, v)| v)
    }
}

/// The content of `meta/info.json`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub(crate) struct Info {
    pub codebase_version: String,
    #[serde(default)]
    pub robot_type: Option<String>,
    pub total_episodes: usize,
    pub total_frames: usize,
    pub total_tasks: usize,
    #[serde(default = "default_chunks_size")]
    pub chunks_size: usize,
    #[serde(default = "default_data_mb")]
    pub data_files_size_in_mb: u64,
    #[serde(default = "default_video_mb")]
    pub video_files_size_in_mb: u64,
    pub fps: u32,
    #[serde(default)]
    pub splits: BTreeMap<String, String>,
    pub data_path: String,
    #[serde(default)]
    pub video_path: Option<String>,
    pub features: Features,
}

fn default_chunks_size() -> usize {
    1000
}
fn default_data_mb() -> u64 {
    100
}
fn default_video_mb() -> u64 {
    200
}

fn scalar(dtype: &str) -> FeatureJson {
    FeatureJson {
        dtype: dtype.into(),
        shape: vec![1],
        names: Value::Null,
        info: None,
    }
}

impl Info {
    /// The `info.json` of a finished dataset with this spec and these totals.
    pub fn from_spec(spec: &DatasetSpec, episodes: usize, frames: usize, tasks: usize) -> Info {
        let mut features = Vec::new();
        for f in &spec.features {
            let (shape, names) = match (f.image, &f.names) {
                (Some(size), _) => (
                    vec![size.height, size.width, 3],
                    serde_json::json!(["height", "width", "channels"]),
                ),
                (None, Some(n)) => (vec![f.dim], Value::from(n.clone())),
                (None, None) => (vec![f.dim], Value::Null),
            };
            features.push((
                f.name.clone(),
                FeatureJson {
                    dtype: f.dtype.as_str().into(),
                    shape,
                    names,
                    info: None,
                },
            ));
        }
        features.push((TIMESTAMP.into(), scalar("float32")));
        for name in [FRAME_INDEX, EPISODE_INDEX, INDEX, TASK_INDEX] {
            features.push((name.into(), scalar("int64")));
        }
        if let Some(labels) = &spec.segment_labels {
            features.push((SEGMENT_INDEX.into(), scalar("int64")));
            let mut label = scalar("int64");
            label.info = Some(serde_json::json!({ "labels": labels }));
            features.push((SEGMENT_LABEL.into(), label));
        }
        Info {
            codebase_version: CODEBASE_VERSION.into(),
            robot_type: spec.robot_type.clone(),
            total_episodes: episodes,
            total_frames: frames,
            total_tasks: tasks,
            chunks_size: spec.chunks_size,
            data_files_size_in_mb: spec.data_files_size_in_mb,
            video_files_size_in_mb: spec.video_files_size_in_mb,
            fps: spec.fps,
            splits: BTreeMap::from([("train".to_string(), format!("0:{episodes}"))]),
            data_path: DEFAULT_DATA_PATH.into(),
            video_path: None,
            features: Features(features),
        }
    }

    pub fn read(path: &Path) -> Result<Info> {
        let text = std::fs::read_to_string(path).map_err(|e| DataError::io(path, e))?;
        let info: Info = serde_json::from_str(&text).map_err(|e| DataError::json(path, e))?;
        if info.codebase_version != CODEBASE_VERSION {
            return Err(DataError::invalid(
                path,
                format!(
                    "codebase_version is '{}', only '{CODEBASE_VERSION}' datasets are supported",
                    info.codebase_version
                ),
            ));
        }
        Ok(info)
    }

    pub fn write(&self, path: &Path) -> Result<()> {
        let text = serde_json::to_string_pretty(self).map_err(|e| DataError::json(path, e))?;
        std::fs::write(path, text).map_err(|e| DataError::io(path, e))
    }

    /// The spec described by `features` (and fps, robot type, file sizes); `path` names the
    /// file in errors.
    pub fn to_spec(&self, path: &Path) -> Result<DatasetSpec> {
        let bad = |m: String| DataError::invalid(path, m);
        let defaults = [
            (TIMESTAMP, "float32"),
            (FRAME_INDEX, "int64"),
            (EPISODE_INDEX, "int64"),
            (INDEX, "int64"),
            (TASK_INDEX, "int64"),
        ];
        for (name, dtype) in defaults {
            let f = self
                .features
                .get(name)
                .ok_or_else(|| bad(format!("features lacks '{name}'")))?;
            if f.dtype != dtype || f.shape != [1] {
                return Err(bad(format!(
                    "feature '{name}' is {} {:?}, expected {dtype} [1]",
                    f.dtype, f.shape
                )));
            }
        }
        let mut spec = DatasetSpec::new(self.fps);
        spec.robot_type = self.robot_type.clone();
        spec.chunks_size = self.chunks_size;
        spec.data_files_size_in_mb = self.data_files_size_in_mb;
        spec.video_files_size_in_mb = self.video_files_size_in_mb;
        for (name, f) in &self.features.0 {
            if defaults.iter().any(|(d, _)| d == name)
                || name == SEGMENT_INDEX
                || name == SEGMENT_LABEL
            {
                continue;
            }
            let dtype = Dtype::parse(&f.dtype).ok_or_else(|| {
                bad(format!(
                    "feature '{name}' has dtype '{}', which disco-data cannot read",
                    f.dtype
                ))
            })?;
            if dtype == Dtype::Image {
                match f.shape.as_slice() {
                    [h, w, 3] if *h > 0 && *w > 0 => {
                        spec.features.push(FeatureSpec::image(name.clone(), *h, *w));
                        continue;
                    }
                    other => {
                        return Err(bad(format!(
                        "image feature '{name}' has shape {other:?}; expected [height, width, 3]"
                    )))
                    }
                }
            }
            let dim = match f.shape.as_slice() {
                [n] if *n > 0 => *n,
                other => {
                    return Err(bad(format!(
                        "feature '{name}' has shape {other:?}; only 1-D shapes [n] are supported"
                    )))
                }
            };
            let names = match &f.names {
                Value::Array(items) if items.len() == dim && items.iter().all(Value::is_string) => {
                    Some(
                        items
                            .iter()
                            .map(|v| v.as_str().unwrap_or_default().to_string())
                            .collect(),
                    )
                }
                _ => None,
            };
            spec.features.push(FeatureSpec {
                name: name.clone(),
                dtype,
                dim,
                names,
                image: None,
            });
        }
        match (
            self.features.get(SEGMENT_INDEX),
            self.features.get(SEGMENT_LABEL),
        ) {
            (None, None) => {}
            (Some(_), Some(label)) => {
                let labels = label
                    .info
                    .as_ref()
                    .and_then(|i| i.get("labels"))
                    .and_then(Value::as_array)
                    .filter(|a| a.iter().all(Value::is_string))
                    .ok_or_else(|| {
                        bad(format!(
                            "feature '{SEGMENT_LABEL}' lacks info.labels (a list of strings)"
                        ))
                    })?;
                spec.segment_labels = Some(
                    labels
                        .iter()
                        .map(|v| v.as_str().unwrap_or_default().to_string())
                        .collect(),
                );
                for name in [SEGMENT_INDEX, SEGMENT_LABEL] {
                    let f = self.features.get(name).expect("checked");
                    if f.dtype != "int64" || f.shape != [1] {
                        return Err(bad(format!("feature '{name}' must be int64 [1]")));
                    }
                }
            }
            _ => {
                return Err(bad(format!(
                    "features must have both '{SEGMENT_INDEX}' and '{SEGMENT_LABEL}' or neither"
                )))
            }
        }
        spec.validate().map_err(|e| bad(e.to_string()))?;
        Ok(spec)
    }
}

/// Fills a LeRobot path template such as `data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet`
/// (Python format fields `{name}` and `{name:0Nd}`).
pub(crate) fn format_path(
    template: &str,
    values: &[(&str, usize)],
) -> std::result::Result<String, String> {
    let mut out = String::with_capacity(template.len() + 8);
    let mut rest = template;
    while let Some(open) = rest.find('{') {
        out.push_str(&rest[..open]);
        let close = rest[open..]
            .find('}')
            .ok_or_else(|| format!("unclosed '{{' in '{template}'"))?
            + open;
        let field = &rest[open + 1..close];
        let (name, fmt) = field.split_once(':').unwrap_or((field, ""));
        let value = values
            .iter()
            .find(|(n, _)| *n == name)
            .map(|(_, v)| *v)
            .ok_or_else(|| format!("unknown field '{{{name}}}' in '{template}'"))?;
        let width = match fmt {
            "" | "d" => 0,
            f if f.starts_with('0') && f.ends_with('d') => f[1..f.len() - 1]
                .parse::<usize>()
                .map_err(|_| format!("bad format '{f}' in '{template}'"))?,
            f => return Err(format!("unsupported format '{f}' in '{template}'")),
        };
        out.push_str(&format!("{value:0width$}"));
        rest = &rest[close + 1..];
    }
    out.push_str(rest);
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn formats_lerobot_templates() {
        let p = format_path(DEFAULT_DATA_PATH, &[("chunk_index", 2), ("file_index", 17)]).unwrap();
        assert_eq!(p, "data/chunk-002/file-017.parquet");
        assert!(format_path("x/{video_key}.mp4", &[("chunk_index", 0)]).is_err());
    }

    #[test]
    fn spec_round_trips_through_info() {
        let spec = DatasetSpec::new(15)
            .with_robot_type("panda")
            .with_feature(FeatureSpec::float32("b", 3).with_names(["x", "y", "z"]))
            .with_feature(FeatureSpec::float32("a", 1))
            .with_feature(FeatureSpec::int64("chunk", 1))
            .with_feature(FeatureSpec::image("observation.images.static", 20, 30))
            .with_segment_labels(["open", "close"]);
        let info = Info::from_spec(&spec, 4, 100, 2);
        let cam = info.features.get("observation.images.static").unwrap();
        assert_eq!(
            serde_json::to_value(cam).unwrap(),
            serde_json::json!({"dtype": "image", "shape": [20, 30, 3],
                               "names": ["height", "width", "channels"]})
        );
        let text = serde_json::to_string(&info).unwrap();
        let back: Info = serde_json::from_str(&text).unwrap();
        assert_eq!(back, info);
        assert_eq!(back.to_spec(Path::new("info.json")).unwrap(), spec);
        // Declared features come first, in declaration order, as in the file.
        let order: Vec<&str> = back.features.0.iter().map(|(k, _)| k.as_str()).collect();
        assert_eq!(
            &order[..5],
            &["b", "a", "chunk", "observation.images.static", "timestamp"]
        );
        let mut odd = info.clone();
        odd.features.0[3].1.shape = vec![20, 30, 4];
        let err = odd.to_spec(Path::new("info.json")).unwrap_err().to_string();
        assert!(
            err.contains("'observation.images.static' has shape [20, 30, 4]"),
            "{err}"
        );
    }
}

//! Per-dimension statistics (min, max, mean, std, count) of every numeric column.
//!
//! They are what normalisers are fitted on, so they are computed exactly: each episode in two
//! passes with f64 accumulation (mean first, then squared deviations, which avoids the
//! cancellation of a sum-of-squares formula), and episodes are combined with the parallel
//! (Chan et al.) formula, the same combination LeRobot's `aggregate_stats` uses.
//! `std` is the population standard deviation (ddof = 0), as in LeRobot's `stats.json`.
//! (The original diffusion-policy normaliser uses torch's unbiased std; its default "limits"
//! mode only needs min/max.)
//!
//! Vector features have stats of shape `[dim]`; image features per-channel stats of shape
//! `[3, 1, 1]` (see [`crate::RgbImage`]), written as nested lists the way LeRobot writes its
//! numpy arrays. Reading accepts any nesting and keeps the shape.

use std::collections::BTreeMap;
use std::path::Path;

use serde::ser::SerializeMap;
use serde::{Deserialize, Deserializer, Serialize, Serializer};
use serde_json::Value;

use crate::error::{DataError, Result};

/// Statistics of one feature, one entry per dimension.
#[derive(Clone, Debug, PartialEq)]
pub struct FeatureStats {
    pub min: Vec<f64>,
    pub max: Vec<f64>,
    pub mean: Vec<f64>,
    pub std: Vec<f64>,
    /// Number of frames; a one-element list on disk, as LeRobot writes it.
    pub count: u64,
    /// Shape of each stat on disk: `[dim]` for vectors, `[3, 1, 1]` for images (the product
    /// is the number of entries).
    pub shape: Vec<usize>,
}

impl FeatureStats {
    /// Stats of `rows` frames of a `dim`-dimensional feature, `value(row, d)` giving each value.
    pub fn from_fn(dim: usize, rows: usize, value: impl Fn(usize, usize) -> f64) -> Self {
        let mut s = FeatureStats {
            min: vec![f64::INFINITY; dim],
            max: vec![f64::NEG_INFINITY; dim],
            mean: vec![0.0; dim],
            std: vec![0.0; dim],
            count: rows as u64,
            shape: vec![dim],
        };
        if rows == 0 {
            s.min.fill(f64::NAN);
            s.max.fill(f64::NAN);
            s.mean.fill(f64::NAN);
            s.std.fill(f64::NAN);
            return s;
        }
        for d in 0..dim {
            let (mut lo, mut hi, mut sum) = (f64::INFINITY, f64::NEG_INFINITY, 0.0);
            for r in 0..rows {
                let x = value(r, d);
                lo = lo.min(x);
                hi = hi.max(x);
                sum += x;
            }
            let mean = sum / rows as f64;
            let mut m2 = 0.0;
            for r in 0..rows {
                let dx = value(r, d) - mean;
                m2 += dx * dx;
            }
            s.min[d] = lo;
            s.max[d] = hi;
            s.mean[d] = mean;
            s.std[d] = (m2 / rows as f64).sqrt();
        }
        s
    }

    /// Stats of row-major `[rows, dim]` f32 values.
    pub fn from_f32(values: &[f32], dim: usize) -> Self {
        Self::from_fn(dim, values.len() / dim.max(1), |r, d| {
            f64::from(values[r * dim + d])
        })
    }

    /// Stats of row-major `[rows, dim]` i64 values.
    pub fn from_i64(values: &[i64], dim: usize) -> Self {
        Self::from_fn(dim, values.len() / dim.max(1), |r, d| {
            values[r * dim + d] as f64
        })
    }

    /// Combines stats of disjoint sets of frames into the stats of their union.
    ///
    /// Returns `None` for an empty list or parts of different shape.
    pub fn merge<'a>(parts: impl IntoIterator<Item = &'a FeatureStats>) -> Option<FeatureStats> {
        let parts: Vec<&FeatureStats> = parts.into_iter().filter(|p| p.count > 0).collect();
        let first = parts.first()?;
        let dim = first.dim();
        if parts
            .iter()
            .any(|p| p.dim() != dim || p.shape != first.shape)
        {
            return None;
        }
        let total: u64 = parts.iter().map(|p| p.count).sum();
        let n = total as f64;
        let mut out = FeatureStats {
            min: vec![f64::INFINITY; dim],
            max: vec![f64::NEG_INFINITY; dim],
            mean: vec![0.0; dim],
            std: vec![0.0; dim],
            count: total,
            shape: first.shape.clone(),
        };
        for d in 0..dim {
            let mean = parts
                .iter()
                .map(|p| p.mean[d] * p.count as f64)
                .sum::<f64>()
                / n;
            let var = parts
                .iter()
                .map(|p| {
                    let dm = p.mean[d] - mean;
                    (p.std[d] * p.std[d] + dm * dm) * p.count as f64
                })
                .sum::<f64>()
                / n;
            out.min[d] = parts.iter().map(|p| p.min[d]).fold(f64::INFINITY, f64::min);
            out.max[d] = parts
                .iter()
                .map(|p| p.max[d])
                .fold(f64::NEG_INFINITY, f64::max);
            out.mean[d] = mean;
            out.std[d] = var.sqrt();
        }
        Some(out)
    }

    /// Number of dimensions.
    pub fn dim(&self) -> usize {
        self.mean.len()
    }

    fn check(&self, name: &str) -> std::result::Result<(), String> {
        let d = self.dim();
        if self.min.len() != d || self.max.len() != d || self.std.len() != d {
            return Err(format!("stats of '{name}' have lists of different lengths"));
        }
        Ok(())
    }
}

/// One stat's values nested to `shape` (a flat list for 1-D shapes).
struct Nested<'a>(&'a [f64], &'a [usize]);

impl Serialize for Nested<'_> {
    fn serialize<S: Serializer>(&self, s: S) -> std::result::Result<S::Ok, S::Error> {
        match self.1 {
            [outer, inner @ ..] if !inner.is_empty() && *outer > 0 => {
                let step = self.0.len() / outer;
                s.collect_seq(self.0.chunks(step.max(1)).map(|c| Nested(c, inner)))
            }
            _ => s.collect_seq(self.0),
        }
    }
}

impl Serialize for FeatureStats {
    fn serialize<S: Serializer>(&self, s: S) -> std::result::Result<S::Ok, S::Error> {
        let mut m = s.serialize_map(Some(5))?;
        m.serialize_entry("min", &Nested(&self.min, &self.shape))?;
        m.serialize_entry("max", &Nested(&self.max, &self.shape))?;
        m.serialize_entry("mean", &Nested(&self.mean, &self.shape))?;
        m.serialize_entry("std", &Nested(&self.std, &self.shape))?;
        m.serialize_entry("count", &[self.count])?;
        m.end()
    }
}

/// Flattens a number or a regularly nested list of numbers, returning the values and shape.
fn flatten(v: &Value) -> std::result::Result<(Vec<f64>, Vec<usize>), String> {
    match v {
        Value::Number(n) => Ok((vec![n.as_f64().unwrap_or(f64::NAN)], vec![])),
        Value::Array(items) => {
            let mut values = Vec::new();
            let mut inner: Option<Vec<usize>> = None;
            for item in items {
                let (vals, shape) = flatten(item)?;
                match &inner {
                    Some(s) if *s != shape => return Err("a ragged nested list".into()),
                    Some(_) => {}
                    None => inner = Some(shape),
                }
                values.extend(vals);
            }
            let mut shape = vec![items.len()];
            shape.extend(inner.unwrap_or_default());
            Ok((values, shape))
        }
        other => Err(format!("{other} where numbers were expected")),
    }
}

impl<'de> Deserialize<'de> for FeatureStats {
    fn deserialize<D: Deserializer<'de>>(d: D) -> std::result::Result<Self, D::Error> {
        #[derive(Deserialize)]
        struct Raw {
            min: Value,
            max: Value,
            mean: Value,
            std: Value,
            #[serde(with = "count_as_list")]
            count: u64,
        }
        let raw = Raw::deserialize(d)?;
        let get = |key: &str, v: &Value| {
            flatten(v).map_err(|m| serde::de::Error::custom(format!("{key}: {m}")))
        };
        let (mean, shape) = get("mean", &raw.mean)?;
        let mut others = Vec::new();
        for (key, v) in [("min", &raw.min), ("max", &raw.max), ("std", &raw.std)] {
            let (values, s) = get(key, v)?;
            if s != shape {
                return Err(serde::de::Error::custom(format!(
                    "{key} has shape {s:?}, mean has {shape:?}"
                )));
            }
            others.push(values);
        }
        let std = others.pop().expect("three");
        let max = others.pop().expect("three");
        let min = others.pop().expect("three");
        Ok(FeatureStats {
            min,
            max,
            mean,
            std,
            count: raw.count,
            // A bare number is one value.
            shape: if shape.is_empty() { vec![1] } else { shape },
        })
    }
}

/// Stats of every numeric column, by column name (the content of `meta/stats.json`).
#[derive(Clone, Debug, Default, PartialEq)]
pub struct DatasetStats {
    pub features: BTreeMap<String, FeatureStats>,
}

impl DatasetStats {
    /// Stats of the column `name`.
    pub fn get(&self, name: &str) -> Option<&FeatureStats> {
        self.features.get(name)
    }

    /// Writes `meta/stats.json`.
    pub fn write(&self, path: &Path) -> Result<()> {
        let text =
            serde_json::to_string_pretty(&self.features).map_err(|e| DataError::json(path, e))?;
        std::fs::write(path, text).map_err(|e| DataError::io(path, e))
    }

    /// Reads a `stats.json` (ours or LeRobot's; extra stats such as quantiles are ignored).
    pub fn read(path: &Path) -> Result<Self> {
        let text = std::fs::read_to_string(path).map_err(|e| DataError::io(path, e))?;
        let features: BTreeMap<String, FeatureStats> =
            serde_json::from_str(&text).map_err(|e| DataError::json(path, e))?;
        for (name, s) in &features {
            s.check(name).map_err(|m| DataError::invalid(path, m))?;
        }
        Ok(DatasetStats { features })
    }
}

/// `count` is `[n]` on disk (LeRobot's shape (1,) array) and a plain number in memory; it is
/// written as `[n]` by `FeatureStats`'s `Serialize`.
mod count_as_list {
    use serde::{Deserialize, Deserializer};

    pub fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<u64, D::Error> {
        #[derive(Deserialize)]
        #[serde(untagged)]
        enum Count {
            List(Vec<u64>),
            One(u64),
        }
        match Count::deserialize(d)? {
            Count::One(n) => Ok(n),
            Count::List(v) if v.len() == 1 => Ok(v[0]),
            Count::List(v) => Err(serde::de::Error::custom(format!(
                "count must be one number, got {} of them",
                v.len()
            ))),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn stats_match_hand_computation() {
        // Two dims over four frames: dim 0 = [1, 2, 3, 6], dim 1 = [-1, -1, -1, -1].
        let v = [1.0f32, -1.0, 2.0, -1.0, 3.0, -1.0, 6.0, -1.0];
        let s = FeatureStats::from_f32(&v, 2);
        assert_eq!(s.count, 4);
        assert_eq!(s.min, vec![1.0, -1.0]);
        assert_eq!(s.max, vec![6.0, -1.0]);
        assert_eq!(s.mean, vec![3.0, -1.0]);
        // Deviations of dim 0: -2, -1, 0, 3 -> squares sum 14 -> var 3.5 (population).
        assert_eq!(s.std, vec![3.5f64.sqrt(), 0.0]);
    }

    #[test]
    fn merge_equals_stats_of_concatenation() {
        let a = [0.1f32, 5.0, -3.25, 7.5, 1e-3];
        let b = [100.0f32, -40.0, 2.0];
        let all: Vec<f32> = a.iter().chain(&b).copied().collect();
        let merged = FeatureStats::merge([
            &FeatureStats::from_f32(&a, 1),
            &FeatureStats::from_f32(&b, 1),
        ])
        .unwrap();
        let direct = FeatureStats::from_f32(&all, 1);
        assert_eq!(merged.count, 8);
        assert_eq!(merged.min, direct.min);
        assert_eq!(merged.max, direct.max);
        assert!((merged.mean[0] - direct.mean[0]).abs() < 1e-12);
        assert!((merged.std[0] - direct.std[0]).abs() < 1e-12);
    }

    #[test]
    fn json_round_trip_is_exact() {
        let mut st = DatasetStats::default();
        st.features
            .insert("x".into(), FeatureStats::from_f32(&[0.1, 0.2, 0.7], 1));
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("stats.json");
        st.write(&p).unwrap();
        let json: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(&p).unwrap()).unwrap();
        assert_eq!(json["x"]["count"], serde_json::json!([3]));
        assert_eq!(DatasetStats::read(&p).unwrap(), st);
    }

    #[test]
    fn image_stats_are_nested_to_their_shape() {
        let mut s = FeatureStats::from_f32(&[0.25, 0.5, 1.0], 3);
        s.shape = vec![3, 1, 1];
        let json = serde_json::to_value(&s).unwrap();
        assert_eq!(
            json["mean"],
            serde_json::json!([[[0.25]], [[0.5]], [[1.0]]])
        );
        assert_eq!(json["count"], serde_json::json!([1]));
        let back: FeatureStats = serde_json::from_value(json).unwrap();
        assert_eq!(back, s);
        // LeRobot's extra stats (quantiles) are ignored; ragged or mismatched shapes are not.
        let ok = r#"{"min":[[[0]]],"max":[[[1]]],"mean":[[[0.5]]],"std":[[[0.1]]],"count":[4],"q01":[[[0]]]}"#;
        let back: FeatureStats = serde_json::from_str(ok).unwrap();
        assert_eq!((&back.shape[..], back.dim()), (&[1, 1, 1][..], 1));
        for bad in [
            r#"{"min":[[0],[0,1]],"max":[[1],[1]],"mean":[[0],[0]],"std":[[0],[0]],"count":[1]}"#,
            r#"{"min":[0,0],"max":[[1],[1]],"mean":[[0],[0]],"std":[[0],[0]],"count":[1]}"#,
        ] {
            assert!(serde_json::from_str::<FeatureStats>(bad).is_err(), "{bad}");
        }
    }
}

//! Deterministic train/validation split by episode.
//!
//! The validation count follows diffusion policy's `get_val_mask`:
//! `n_val = min(max(1, round(n * val_ratio)), n - 1)` (Python's round, ties to even), and none
//! when `val_ratio <= 0`, so there is always at least one training episode. Which episodes are
//! chosen comes from a small self-contained generator (SplitMix64 driving a partial
//! Fisher–Yates shuffle) rather than numpy's, so the split for a seed never changes with a
//! dependency upgrade; it does not reproduce numpy's choice of episodes.
//!
//! A dataset's split is stored beside it in [`SPLIT_FILE`] (`meta/disco_split.json`), as
//! pretty JSON `{"heldout": [...], "train": [...]}`: [`EpisodeSplit::write`] and
//! [`EpisodeSplit::read`].

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::error::{DataError, Result};

/// File (under the dataset root) holding the episode split.
pub const SPLIT_FILE: &str = "meta/disco_split.json";

/// SplitMix64: tiny, well-mixed, and fixed forever (a split must stay reproducible).
#[derive(Clone, Debug)]
pub(crate) struct SplitMix64(u64);

impl SplitMix64 {
    pub(crate) fn new(seed: u64) -> Self {
        SplitMix64(seed)
    }

    pub(crate) fn next_u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }

    /// Uniform in `0..n` (n > 0), by rejection so there is no modulo bias.
    pub(crate) fn below(&mut self, n: u64) -> u64 {
        let zone = u64::MAX - (u64::MAX % n);
        loop {
            let x = self.next_u64();
            if x < zone {
                return x % n;
            }
        }
    }

    /// Shuffles the first `k` positions of `items` into a uniform random k-subset (in random order).
    pub(crate) fn partial_shuffle<T>(&mut self, items: &mut [T], k: usize) {
        let n = items.len();
        for i in 0..k.min(n) {
            let j = i + self.below((n - i) as u64) as usize;
            items.swap(i, j);
        }
    }
}

/// Episode indices of each side of the split, each sorted ascending: the episodes trained on,
/// and those held out (validation; goal examples are drawn from them).
///
/// Its file form is [`SPLIT_FILE`]; the fields are serialised in this order (held out first,
/// as the split files written so far have them).
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct EpisodeSplit {
    /// Absent in a file: none held out.
    #[serde(default)]
    pub heldout: Vec<usize>,
    pub train: Vec<usize>,
}

impl EpisodeSplit {
    /// Splits episodes `0..num_episodes`, holding out about `val_ratio` of them.
    pub fn new(num_episodes: usize, val_ratio: f64, seed: u64) -> Result<Self> {
        if !(0.0..=1.0).contains(&val_ratio) {
            return Err(DataError::Argument(format!(
                "val_ratio must be in [0, 1], got {val_ratio}"
            )));
        }
        let n_val = if val_ratio <= 0.0 || num_episodes == 0 {
            0
        } else {
            let rounded = (num_episodes as f64 * val_ratio).round_ties_even() as usize;
            rounded.max(1).min(num_episodes - 1)
        };
        let mut order: Vec<usize> = (0..num_episodes).collect();
        SplitMix64::new(seed).partial_shuffle(&mut order, n_val);
        let mut heldout = order[..n_val].to_vec();
        let mut train = order[n_val..].to_vec();
        heldout.sort_unstable();
        train.sort_unstable();
        Ok(EpisodeSplit { heldout, train })
    }

    /// Every one of `num_episodes` episodes trained on, none held out (a teacher dataset's
    /// split, say).
    pub fn all_train(num_episodes: usize) -> Self {
        EpisodeSplit {
            heldout: Vec::new(),
            train: (0..num_episodes).collect(),
        }
    }

    /// Where the split of the dataset at `root` is stored.
    pub fn path(root: &Path) -> PathBuf {
        root.join(SPLIT_FILE)
    }

    /// Writes the split of the dataset at `root` ([`SPLIT_FILE`], pretty JSON, atomically);
    /// returns the file written.
    pub fn write(&self, root: &Path) -> Result<PathBuf> {
        let path = Self::path(root);
        let json = serde_json::to_vec_pretty(self).map_err(|e| DataError::json(&path, e))?;
        disco_io::write_atomic(&path, &json)?;
        Ok(path)
    }

    /// Reads the split of the dataset at `root` ([`SPLIT_FILE`], written by `disco play`).
    /// Errors name the file; a split without training episodes is one.
    pub fn read(root: &Path) -> Result<Self> {
        let path = Self::path(root);
        let text = std::fs::read_to_string(&path).map_err(|e| {
            DataError::invalid(
                &path,
                format!("cannot read the episode split (written by `disco play`): {e}"),
            )
        })?;
        let split: EpisodeSplit = serde_json::from_str(&text).map_err(|e| {
            DataError::invalid(
                &path,
                format!("not an episode split (\"train\" and \"heldout\" episode lists): {e}"),
            )
        })?;
        if split.train.is_empty() {
            return Err(DataError::invalid(&path, "no training episodes"));
        }
        Ok(split)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn counts_follow_get_val_mask() {
        let n_val = |n, r| EpisodeSplit::new(n, r, 0).unwrap().heldout.len();
        assert_eq!(n_val(100, 0.02), 2);
        assert_eq!(n_val(10, 0.02), 1, "at least one validation episode");
        assert_eq!(n_val(1, 0.5), 0, "at least one training episode");
        assert_eq!(n_val(10, 0.0), 0);
        assert_eq!(n_val(10, 0.25), 2, "round(2.5) is 2 in Python");
        assert_eq!(n_val(10, 0.35), 4, "round(3.5) is 4");
        assert_eq!(n_val(4, 1.0), 3);
        assert!(EpisodeSplit::new(4, 1.5, 0).is_err());
    }

    #[test]
    fn deterministic_disjoint_and_seed_dependent() {
        let a = EpisodeSplit::new(50, 0.2, 42).unwrap();
        assert_eq!(a, EpisodeSplit::new(50, 0.2, 42).unwrap());
        assert_ne!(a.heldout, EpisodeSplit::new(50, 0.2, 43).unwrap().heldout);
        let mut all: Vec<usize> = a.train.iter().chain(&a.heldout).copied().collect();
        all.sort_unstable();
        assert_eq!(all, (0..50).collect::<Vec<_>>());
        // Pinned: the split for a seed must never change.
        assert_eq!(
            EpisodeSplit::new(10, 0.3, 7).unwrap().heldout,
            PINNED_SEED7.to_vec()
        );
    }

    const PINNED_SEED7: [usize; 3] = [0, 4, 7];

    #[test]
    fn split_file_round_trips_in_the_format_written_so_far() {
        let root = tempfile::tempdir().unwrap();
        std::fs::create_dir(root.path().join("meta")).unwrap();
        let split = EpisodeSplit::new(4, 0.5, 0).unwrap();
        let path = split.write(root.path()).unwrap();
        assert_eq!(path, root.path().join(SPLIT_FILE));
        // What `json!({"train": .., "heldout": ..})` printed pretty gave (keys sorted).
        let want = format!(
            "{{\n  \"heldout\": [\n    {},\n    {}\n  ],\n  \"train\": [\n    {},\n    {}\n  ]\n}}",
            split.heldout[0], split.heldout[1], split.train[0], split.train[1]
        );
        assert_eq!(std::fs::read_to_string(&path).unwrap(), want);
        assert_eq!(EpisodeSplit::read(root.path()).unwrap(), split);
        let all = EpisodeSplit::all_train(3);
        all.write(root.path()).unwrap();
        assert_eq!(
            std::fs::read_to_string(&path).unwrap(),
            "{\n  \"heldout\": [],\n  \"train\": [\n    0,\n    1,\n    2\n  ]\n}"
        );
        // Only the training episodes are required.
        std::fs::write(&path, r#"{"train": [1]}"#).unwrap();
        assert_eq!(
            EpisodeSplit::read(root.path()).unwrap(),
            EpisodeSplit {
                heldout: vec![],
                train: vec![1]
            }
        );
    }

    #[test]
    fn bad_split_files_are_errors_naming_the_file() {
        let root = tempfile::tempdir().unwrap();
        let path = root.path().join(SPLIT_FILE);
        let err = |root: &Path| EpisodeSplit::read(root).unwrap_err().to_string();
        let e = err(root.path());
        assert!(
            e.contains(&*path.to_string_lossy()) && e.contains("disco play"),
            "{e}"
        );
        std::fs::create_dir(root.path().join("meta")).unwrap();
        for (text, why) in [
            ("not json", "not an episode split"),
            (r#"{"heldout": [0]}"#, "not an episode split"),
            (r#"{"train": [], "heldout": [0]}"#, "no training episodes"),
        ] {
            std::fs::write(&path, text).unwrap();
            let e = err(root.path());
            assert!(
                e.contains(&*path.to_string_lossy()) && e.contains(why),
                "{text}: {e}"
            );
        }
        let unwritable = root.path().join("missing");
        let e = EpisodeSplit::all_train(1).write(&unwritable).unwrap_err();
        assert!(
            e.to_string().contains("missing/meta/disco_split.json"),
            "{e}"
        );
    }

    #[test]
    fn splitmix64_matches_reference_vectors() {
        // Outputs of Vigna's splitmix64.c for seed 1234567.
        let mut r = SplitMix64::new(1234567);
        assert_eq!(r.next_u64(), 6457827717110365317);
        assert_eq!(r.next_u64(), 3203168211198807973);
    }
}

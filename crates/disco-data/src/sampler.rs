//! Fixed-length training windows over episodes, with edge padding: a port of diffusion
//! policy's `SequenceSampler` / `create_indices` (`diffusion_policy/common/sampler.py`).
//!
//! For an episode of length `L` starting at global frame `s`, the reference loops
//! `for idx in range(-pad_before, L - horizon + pad_after + 1)` and keeps, per window,
//! `buffer_start = max(idx, 0) + s`, `buffer_end = min(idx + horizon, L) + s`,
//! `sample_start = buffer_start - (idx + s)` and
//! `sample_end = horizon - ((idx + horizon + s) - buffer_end)`; the output window copies the
//! loaded frames to `[sample_start, sample_end)` and replicates the first loaded frame before
//! and the last one after. Policies use `pad_before = n_obs_steps - 1` and
//! `pad_after = n_action_steps - 1`, giving `L - horizon + n_obs_steps + n_action_steps - 1`
//! windows per episode (L − 7 for horizon 16, To 2, Ta 8); padding is clamped to
//! `[0, horizon - 1]` as in the reference. There is no padding mask, as in the reference.
//!
//! Windows are stored as those four indices, not as copied data: a trainer turns a batch of
//! window ids into one flat gather index list ([`SequenceSampler::gather`]) and indexes the
//! dataset's feature Vecs directly.

use crate::error::{DataError, Result};
use crate::reader::Dataset;

/// One window, as the reference's `indices` row plus the episode it belongs to.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Window {
    pub episode: usize,
    /// First loaded frame (dataset-global).
    pub buffer_start: usize,
    /// One past the last loaded frame (dataset-global).
    pub buffer_end: usize,
    /// Position in the window where the loaded frames begin (earlier steps repeat the first).
    pub sample_start: usize,
    /// Position in the window where the loaded frames end (later steps repeat the last).
    pub sample_end: usize,
}

impl Window {
    /// The dataset frame at window step `k` (edge-replicated outside the loaded range).
    pub fn frame(&self, k: usize) -> usize {
        let loaded = self.buffer_end - self.buffer_start;
        let j = k.saturating_sub(self.sample_start).min(loaded - 1);
        self.buffer_start + j
    }

    /// Whether step `k` is padding (a replicated edge frame) rather than its own frame.
    pub fn is_pad(&self, k: usize) -> bool {
        k < self.sample_start || k >= self.sample_end
    }
}

/// All windows of a set of episodes, in episode then start order (the reference's order).
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct SequenceSampler {
    horizon: usize,
    pad_before: usize,
    pad_after: usize,
    windows: Vec<Window>,
}

impl SequenceSampler {
    /// Windows of `horizon` steps over `episodes`, given as `(episode id, start, end)` with
    /// dataset-global frame ranges.
    pub fn new(
        episodes: impl IntoIterator<Item = (usize, usize, usize)>,
        horizon: usize,
        pad_before: usize,
        pad_after: usize,
    ) -> Result<Self> {
        if horizon == 0 {
            return Err(DataError::Argument(
                "sampler horizon must be positive".into(),
            ));
        }
        let pad_before = pad_before.min(horizon - 1);
        let pad_after = pad_after.min(horizon - 1);
        let mut windows = Vec::new();
        for (episode, s, e) in episodes {
            if e < s {
                return Err(DataError::Argument(format!(
                    "episode {episode} has end {e} before start {s}"
                )));
            }
            if e == s {
                continue; // nothing to load; the reference would index an empty range
            }
            let len = (e - s) as i64;
            let (h, pb, pa) = (horizon as i64, pad_before as i64, pad_after as i64);
            for idx in -pb..(len - h + pa + 1) {
                let buffer_start = idx.max(0) + s as i64;
                let buffer_end = (idx + h).min(len) + s as i64;
                let sample_start = buffer_start - (idx + s as i64);
                let sample_end = h - ((idx + h + s as i64) - buffer_end);
                windows.push(Window {
                    episode,
                    buffer_start: buffer_start as usize,
                    buffer_end: buffer_end as usize,
                    sample_start: sample_start as usize,
                    sample_end: sample_end as usize,
                });
            }
        }
        Ok(SequenceSampler {
            horizon,
            pad_before,
            pad_after,
            windows,
        })
    }

    /// The policy convention: `pad_before = n_obs_steps - 1`, `pad_after = n_action_steps - 1`,
    /// over the listed episodes of `dataset` (e.g. the train split).
    pub fn for_policy(
        dataset: &Dataset,
        episodes: &[usize],
        horizon: usize,
        n_obs_steps: usize,
        n_action_steps: usize,
    ) -> Result<Self> {
        if n_obs_steps == 0 || n_action_steps == 0 {
            return Err(DataError::Argument(
                "n_obs_steps and n_action_steps must be positive".into(),
            ));
        }
        let all = dataset.episodes();
        let mut ranges = Vec::with_capacity(episodes.len());
        for &i in episodes {
            let ep = all.get(i).ok_or_else(|| {
                DataError::Argument(format!("episode {i} out of range ({})", all.len()))
            })?;
            ranges.push((i, ep.start, ep.end));
        }
        Self::new(ranges, horizon, n_obs_steps - 1, n_action_steps - 1)
    }

    pub fn horizon(&self) -> usize {
        self.horizon
    }

    pub fn pad_before(&self) -> usize {
        self.pad_before
    }

    pub fn pad_after(&self) -> usize {
        self.pad_after
    }

    pub fn len(&self) -> usize {
        self.windows.len()
    }

    pub fn is_empty(&self) -> bool {
        self.windows.is_empty()
    }

    pub fn windows(&self) -> &[Window] {
        &self.windows
    }

    /// Appends to `out` the dataset frame of every step of each listed window:
    /// `out[b * horizon + k]` is step `k` of window `window_ids[b]`. Gathering a feature's rows
    /// at these frames gives a `[batch, horizon, dim]` tensor.
    pub fn gather(&self, window_ids: &[usize], out: &mut Vec<usize>) -> Result<()> {
        out.reserve(window_ids.len() * self.horizon);
        for &w in window_ids {
            let win = self.windows.get(w).ok_or_else(|| {
                DataError::Argument(format!("window {w} out of range ({})", self.windows.len()))
            })?;
            out.extend((0..self.horizon).map(|k| win.frame(k)));
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn w(episode: usize, bs: usize, be: usize, ss: usize, se: usize) -> Window {
        Window {
            episode,
            buffer_start: bs,
            buffer_end: be,
            sample_start: ss,
            sample_end: se,
        }
    }

    /// Two episodes (episode_ends = [5, 8]), horizon 4, pad_before 1, pad_after 1. The expected
    /// rows were worked out by hand from the reference loop quoted in the module docs.
    #[test]
    fn reproduces_reference_indices() {
        let s = SequenceSampler::new([(0, 0, 5), (1, 5, 8)], 4, 1, 1).unwrap();
        let expected = vec![
            // episode 0 (L = 5): idx = -1, 0, 1, 2
            w(0, 0, 3, 1, 4),
            w(0, 0, 4, 0, 4),
            w(0, 1, 5, 0, 4),
            w(0, 2, 5, 0, 3),
            // episode 1 (L = 3, shorter than the horizon): idx = -1, 0
            w(1, 5, 8, 1, 4),
            w(1, 5, 8, 0, 3),
        ];
        assert_eq!(s.windows(), expected.as_slice());
        let frames: Vec<Vec<usize>> = s
            .windows()
            .iter()
            .map(|w| (0..4).map(|k| w.frame(k)).collect())
            .collect();
        assert_eq!(
            frames,
            vec![
                vec![0, 0, 1, 2],
                vec![0, 1, 2, 3],
                vec![1, 2, 3, 4],
                vec![2, 3, 4, 4],
                vec![5, 5, 6, 7],
                vec![5, 6, 7, 7],
            ]
        );
        assert!(s.windows()[0].is_pad(0) && !s.windows()[0].is_pad(1));
        assert!(s.windows()[3].is_pad(3) && !s.windows()[3].is_pad(2));
        let mut g = Vec::new();
        s.gather(&[3, 4], &mut g).unwrap();
        assert_eq!(g, vec![2, 3, 4, 4, 5, 5, 6, 7]);
    }

    /// The paper setting (horizon 16, To 2, Ta 8): L − 7 windows, "current" frame
    /// `idx + To − 1` running over 0..=L−8, every step the clamped frame `idx + k`.
    #[test]
    fn paper_setting_counts_and_clamps() {
        let len = 30;
        let s = SequenceSampler::new([(0, 100, 100 + len)], 16, 1, 7).unwrap();
        assert_eq!(s.len(), len - 7);
        for (n, win) in s.windows().iter().enumerate() {
            let idx = n as i64 - 1;
            assert_eq!(win.frame(1) as i64 - 100, idx + 1, "current obs frame");
            for k in 0..16 {
                let want = (idx + k as i64).clamp(0, len as i64 - 1) + 100;
                assert_eq!(win.frame(k) as i64, want);
            }
        }
    }

    #[test]
    fn too_short_episodes_and_clamped_padding() {
        // L = 1 with horizon 4, pads 1/1: range(-1, -1) is empty, as in the reference.
        assert!(SequenceSampler::new([(0, 0, 1)], 4, 1, 1)
            .unwrap()
            .is_empty());
        // Padding beyond horizon - 1 is clamped like the reference's create_indices.
        let s = SequenceSampler::new([(0, 0, 2)], 3, 10, 10).unwrap();
        assert_eq!((s.pad_before(), s.pad_after()), (2, 2));
        assert_eq!(
            s.len(),
            4,
            "L - horizon + pad_before + pad_after + 1 = 2 - 3 + 2 + 2 + 1"
        );
        assert!(s.gather(&[99], &mut Vec::new()).is_err());
    }
}

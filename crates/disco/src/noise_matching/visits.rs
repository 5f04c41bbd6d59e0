//! The states a student's own sampler visited and the teacher's ε' at each.

use burn::tensor::{Device, Tensor, TensorData};
use disco_nn::burn;

/// One row per (environment, denoising step) of the student's sampling calls: the noisy
/// chunk `x` and timestep `t` it stood at, the normalised observation history it was
/// conditioned on, and the guided teacher's ε' there (the regression target), all on the host.
#[derive(Debug, Default)]
pub(crate) struct Visits {
    chunk_len: usize,
    cond_dim: usize,
    x: Vec<f32>,
    cond: Vec<f32>,
    timesteps: Vec<usize>,
    targets: Vec<f32>,
    /// The episode each row was visited in.
    episodes: Vec<u64>,
    shape: [usize; 2],
}

impl Visits {
    pub(crate) fn clear(&mut self) {
        self.x.clear();
        self.cond.clear();
        self.timesteps.clear();
        self.targets.clear();
        self.episodes.clear();
    }

    pub(crate) fn len(&self) -> usize {
        self.timesteps.len()
    }

    /// Appends a batch: `x` and `target` `[B, horizon, A]`, `cond` `[B, C]`, all rows at
    /// timestep `t`, row `i` from episode `episodes[i]`.
    ///
    /// # Panics
    /// If the shapes differ from the rows already held or between the arguments.
    pub(crate) fn push(
        &mut self,
        x: &Tensor<3>,
        t: usize,
        cond: &Tensor<2>,
        target: Tensor<3>,
        episodes: &[u64],
    ) {
        let [b, h, a] = x.dims();
        assert_eq!(episodes.len(), b, "visits: one episode per row");
        let [cb, c] = cond.dims();
        assert!(
            cb == b && target.dims() == [b, h, a],
            "visits: a batch of {b} chunks, {cb} histories and {:?} targets",
            target.dims()
        );
        if self.timesteps.is_empty() {
            (self.chunk_len, self.cond_dim, self.shape) = (h * a, c, [h, a]);
        }
        assert!(
            (self.chunk_len, self.cond_dim) == (h * a, c),
            "visits: {h} × {a} chunks and {c}-wide histories after {} and {}",
            self.chunk_len,
            self.cond_dim
        );
        let host = |t: TensorData| t.try_into_vec_as::<f32>().expect("f32 tensor");
        self.x.extend(host(x.clone().into_data()));
        self.targets.extend(host(target.into_data()));
        self.cond.extend(host(cond.clone().into_data()));
        self.timesteps.extend(std::iter::repeat_n(t, b));
        self.episodes.extend_from_slice(episodes);
    }

    /// Keeps only the rows of episodes `keep` accepts.
    pub(crate) fn retain_episodes(&mut self, keep: impl Fn(u64) -> bool) {
        let (ch, cd) = (self.chunk_len, self.cond_dim);
        let mut w = 0;
        for r in 0..self.len() {
            if !keep(self.episodes[r]) {
                continue;
            }
            self.x.copy_within(r * ch..(r + 1) * ch, w * ch);
            self.targets.copy_within(r * ch..(r + 1) * ch, w * ch);
            self.cond.copy_within(r * cd..(r + 1) * cd, w * cd);
            self.timesteps[w] = self.timesteps[r];
            self.episodes[w] = self.episodes[r];
            w += 1;
        }
        self.x.truncate(w * ch);
        self.targets.truncate(w * ch);
        self.cond.truncate(w * cd);
        self.timesteps.truncate(w);
        self.episodes.truncate(w);
    }

    /// Rows `rows` as tensors on `device`: noisy chunks, timesteps, histories, targets.
    pub(crate) fn batch(
        &self,
        rows: &[usize],
        device: &Device,
    ) -> (Tensor<3>, Tensor<1>, Tensor<2>, Tensor<3>) {
        let gather = |values: &[f32], width: usize| -> Vec<f32> {
            rows.iter()
                .flat_map(|&r| &values[r * width..(r + 1) * width])
                .copied()
                .collect()
        };
        let b = rows.len();
        let [h, a] = self.shape;
        let chunks = |values: &[f32]| {
            Tensor::<3>::from_data(TensorData::new(gather(values, h * a), [b, h, a]), device)
        };
        let t: Vec<f32> = rows.iter().map(|&r| self.timesteps[r] as f32).collect();
        (
            chunks(&self.x),
            Tensor::<1>::from_data(TensorData::new(t, [b]), device),
            Tensor::<2>::from_data(
                TensorData::new(gather(&self.cond, self.cond_dim), [b, self.cond_dim]),
                device,
            ),
            chunks(&self.targets),
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn batches_gather_the_rows_asked_for() {
        let d = Device::flex();
        let chunk =
            |v: f32| Tensor::<3>::from_data(TensorData::new(vec![v, v + 0.5], [1, 2, 1]), &d);
        let cond = |v: f32| Tensor::<2>::from_data(TensorData::new(vec![v], [1, 1]), &d);
        let mut visits = Visits::default();
        visits.push(&chunk(1.0), 90, &cond(10.0), chunk(-1.0), &[7]);
        visits.push(&chunk(2.0), 80, &cond(20.0), chunk(-2.0), &[8]);
        assert_eq!(visits.len(), 2);
        let (x, t, c, target) = visits.batch(&[1, 0, 1], &d);
        let v = |t: TensorData| t.try_into_vec_as::<f32>().unwrap();
        assert_eq!(v(x.into_data()), [2.0, 2.5, 1.0, 1.5, 2.0, 2.5]);
        assert_eq!(v(t.into_data()), [80.0, 90.0, 80.0]);
        assert_eq!(v(c.into_data()), [20.0, 10.0, 20.0]);
        assert_eq!(v(target.into_data()), [-2.0, -1.5, -1.0, -0.5, -2.0, -1.5]);
        visits.retain_episodes(|e| e == 8);
        assert_eq!(visits.len(), 1);
        let (x, t, c, target) = visits.batch(&[0], &d);
        assert_eq!(v(x.into_data()), [2.0, 2.5]);
        assert_eq!(v(t.into_data()), [80.0]);
        assert_eq!(v(c.into_data()), [20.0]);
        assert_eq!(v(target.into_data()), [-2.0, -1.5]);
        visits.clear();
        assert_eq!(visits.len(), 0);
    }
}

//! The seeded random streams of a training run and the epoch order built on them.
//!
//! Every random draw of update `s` comes from a stream keyed on `(seed, purpose)` at index
//! `s` (or epoch `e`), never from a generator carried from one update to the next. That is
//! what makes an update a pure function of the seed and its index, and so what lets a run
//! resume from a checkpoint that stores no generator state.

use std::marker::PhantomData;

use rand::seq::SliceRandom;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

/// What the random streams of one pipeline are for: an enum per pipeline, because what
/// "noise" is and which other draws an update makes differ between them.
pub(crate) trait Purpose: Copy {
    /// Bytes 16..24 of every key of the pipeline's streams, so that two pipelines trained
    /// with the same seed do not share draws.
    const DOMAIN: [u8; 8];
    /// The purpose of [`EpochOrder`]'s permutations (stream `e` shuffles epoch `e`).
    const SHUFFLE: Self;
    /// Bytes 8..16 of the key: distinct for each purpose of the pipeline.
    fn id(self) -> u64;
}

/// The random stream for `(seed, purpose, index)`: ChaCha8 keyed on the seed, the purpose and
/// the pipeline's domain, on stream `index`, so no two epochs or updates share draws and each
/// can be regenerated alone.
///
/// The key layout is part of every checkpoint's meaning (a resumed run must redraw exactly
/// what the interrupted one would have), so it must not change.
pub(crate) fn stream<P: Purpose>(seed: u64, purpose: P, index: u64) -> ChaCha8Rng {
    let mut key = [0u8; 32];
    key[..8].copy_from_slice(&seed.to_le_bytes());
    key[8..16].copy_from_slice(&purpose.id().to_le_bytes());
    key[16..24].copy_from_slice(&P::DOMAIN);
    let mut rng = ChaCha8Rng::from_seed(key);
    rng.set_stream(index);
    rng
}

/// The order in which a run visits its `len` training items (the policy's windows, the
/// dynamics model's frames): epoch `e` is a permutation of all items shuffled by the stream
/// `(seed, P::SHUFFLE, e)`, and the batches tile the epochs back to back (a batch may span two
/// epochs). Update `s` always sees the same items, so a resumed run continues the exact
/// sequence without saving any generator state.
pub(crate) struct EpochOrder<P> {
    seed: u64,
    len: usize,
    /// The permutation of the last epoch used (batches visit epochs in order).
    epoch: Option<(u64, Vec<usize>)>,
    purpose: PhantomData<P>,
}

impl<P: Purpose> EpochOrder<P> {
    pub(crate) fn new(seed: u64, len: usize) -> Self {
        assert!(len > 0, "EpochOrder: nothing to visit");
        Self {
            seed,
            len,
            epoch: None,
            purpose: PhantomData,
        }
    }

    /// The item ids of update `step` with `batch_size` items, into `out`.
    pub(crate) fn batch(&mut self, step: u64, batch_size: usize, out: &mut Vec<usize>) {
        out.clear();
        let start = step as u128 * batch_size as u128;
        for pos in start..start + batch_size as u128 {
            let epoch = (pos / self.len as u128) as u64;
            let i = (pos % self.len as u128) as usize;
            out.push(self.permutation(epoch)[i]);
        }
    }

    fn permutation(&mut self, epoch: u64) -> &[usize] {
        if self.epoch.as_ref().is_none_or(|(e, _)| *e != epoch) {
            let mut perm: Vec<usize> = (0..self.len).collect();
            perm.shuffle(&mut stream(self.seed, P::SHUFFLE, epoch));
            self.epoch = Some((epoch, perm));
        }
        &self.epoch.as_ref().expect("just set").1
    }
}

#[cfg(test)]
mod tests {
    use rand::RngCore;

    use super::*;

    #[derive(Clone, Copy)]
    enum Test {
        Shuffle,
        Other,
    }

    impl Purpose for Test {
        const DOMAIN: [u8; 8] = *b"testtest";
        const SHUFFLE: Self = Test::Shuffle;
        fn id(self) -> u64 {
            match self {
                Test::Shuffle => 1,
                Test::Other => 7,
            }
        }
    }

    #[test]
    fn streams_keep_their_key_layout() {
        let mut key = [0u8; 32];
        key[..8].copy_from_slice(&5u64.to_le_bytes());
        key[8..16].copy_from_slice(&7u64.to_le_bytes());
        key[16..24].copy_from_slice(b"testtest");
        let mut expected = ChaCha8Rng::from_seed(key);
        expected.set_stream(3);
        assert_eq!(
            stream(5, Test::Other, 3).next_u64(),
            expected.next_u64(),
            "seed, purpose, domain; index as the stream"
        );
        assert_ne!(
            stream(5, Test::Other, 3).next_u64(),
            stream(5, Test::Shuffle, 3).next_u64()
        );
    }

    #[test]
    fn epoch_order_covers_each_epoch_once_and_is_reproducible() {
        let mut order = EpochOrder::<Test>::new(7, 10);
        let (mut seen, mut batch) = (Vec::new(), Vec::new());
        for step in 0..5 {
            order.batch(step, 4, &mut batch);
            seen.extend_from_slice(&batch);
        }
        // 20 positions = two epochs, each a permutation of 0..10.
        for epoch in seen.chunks(10) {
            let mut e = epoch.to_vec();
            e.sort_unstable();
            assert_eq!(e, (0..10).collect::<Vec<_>>());
        }
        assert_ne!(seen[..10], seen[10..], "epochs are shuffled differently");
        let mut fresh = EpochOrder::<Test>::new(7, 10);
        fresh.batch(3, 4, &mut batch);
        assert_eq!(
            batch,
            seen[12..16],
            "update 3 sees the same items from scratch"
        );
    }
}

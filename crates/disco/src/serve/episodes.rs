//! The server's episodes: per client-named episode, the last `obs_horizon` observation frames
//! and camera frames (the first observation after a reset fills every slot, as LeRobot's
//! policies, [`crate::rollout::ActionSelector`] and the rollout engine do) and the episode's
//! noise stream.
//!
//! A chunk request takes the episode's history as it is when the request arrives and lends
//! the noise stream to the policy worker, which gives it back when the chunk is drawn; while
//! it is lent the episode cannot ask for another chunk. A reset starts a new generation, so a
//! stream given back for an episode reset meanwhile is dropped.

use std::collections::HashMap;
use std::sync::Mutex;
use std::time::{Duration, Instant};

use rand_chacha::ChaCha8Rng;
use tonic::Status;

use crate::rollout::episode_rngs;

/// One episode's state.
struct Episode {
    generation: u64,
    /// The episode number its noise stream is drawn for (what policies see as the row's
    /// episode).
    number: u64,
    /// None while lent to the worker.
    rng: Option<ChaCha8Rng>,
    /// `obs_horizon × obs_dim` values, oldest frame first; empty before the first observation.
    history: Vec<f32>,
    /// Per camera, `obs_horizon` RGB frames, oldest first (empty before the first).
    images: Vec<Vec<u8>>,
    last_timestep: Option<u64>,
    /// The newest observation's chunk was not drawn (refused, too late, failed): the client
    /// may send that observation again, at the same timestep, to ask once more.
    retry: bool,
    touched: Instant,
}

/// What a chunk request takes from its episode.
pub struct Lent {
    pub generation: u64,
    pub number: u64,
    pub rng: ChaCha8Rng,
    pub history: Vec<f32>,
    pub images: Vec<Vec<u8>>,
}

/// One observation, checked: its frame and one RGB frame per camera.
pub struct Observed {
    pub frame: Vec<f32>,
    pub images: Vec<Vec<u8>>,
}

/// Every live episode, by the client's id.
pub struct Episodes {
    obs_horizon: usize,
    obs_dim: usize,
    cameras: usize,
    capacity: usize,
    idle: Duration,
    table: Mutex<HashMap<String, Episode>>,
    generations: std::sync::atomic::AtomicU64,
}

impl Episodes {
    /// Histories of `obs_horizon` frames of `obs_dim` values and of `cameras` camera frames;
    /// at most `capacity` episodes at once, one untouched for `idle` may be dropped to make
    /// room for a new one.
    pub fn new(
        obs_horizon: usize,
        obs_dim: usize,
        cameras: usize,
        capacity: usize,
        idle: Duration,
    ) -> Self {
        Self {
            obs_horizon,
            obs_dim,
            cameras,
            capacity,
            idle,
            table: Mutex::new(HashMap::new()),
            generations: Default::default(),
        }
    }

    /// Episodes held now.
    pub fn len(&self) -> usize {
        self.lock().len()
    }

    /// Starts (or restarts) episode `id` with the noise stream of episode `episode` of a cell
    /// seeded `seed`.
    pub fn reset(&self, id: &str, seed: u64, episode: u64) -> Result<(), Status> {
        check_id(id)?;
        let mut table = self.lock();
        if !table.contains_key(id) && table.len() >= self.capacity {
            let now = Instant::now();
            table.retain(|_, e| now.duration_since(e.touched) < self.idle);
            if table.len() >= self.capacity {
                return Err(Status::resource_exhausted(format!(
                    "{} episodes are open (the server's --max-episodes); end one first",
                    table.len()
                )));
            }
        }
        let generation = self
            .generations
            .fetch_add(1, std::sync::atomic::Ordering::Relaxed);
        table.insert(
            id.to_string(),
            Episode {
                generation,
                number: episode,
                rng: Some(episode_rngs(seed, episode).1),
                history: Vec::new(),
                images: vec![Vec::new(); self.cameras],
                last_timestep: None,
                retry: false,
                touched: Instant::now(),
            },
        );
        Ok(())
    }

    /// Forgets episode `id`.
    pub fn end(&self, id: &str) -> Result<(), Status> {
        self.lock()
            .remove(id)
            .map(drop)
            .ok_or_else(|| never_reset(id))
    }

    /// Records `obs` (already checked: `obs_dim` finite values, one frame per camera) as
    /// episode `id`'s observation at `timestep`.
    pub fn record(&self, id: &str, timestep: u64, obs: &Observed) -> Result<(), Status> {
        let mut table = self.lock();
        let episode = table.get_mut(id).ok_or_else(|| never_reset(id))?;
        self.push(episode, timestep, obs)
    }

    /// Records `obs` as [`record`](Self::record) does and lends the episode's histories and
    /// noise stream for one chunk.
    pub fn record_and_lend(&self, id: &str, timestep: u64, obs: &Observed) -> Result<Lent, Status> {
        let mut table = self.lock();
        let episode = table.get_mut(id).ok_or_else(|| never_reset(id))?;
        if episode.rng.is_none() {
            return Err(Status::failed_precondition(format!(
                "episode_id {id:?} already has a chunk being drawn; wait for it before asking again"
            )));
        }
        self.push(episode, timestep, obs)?;
        Ok(Lent {
            generation: episode.generation,
            number: episode.number,
            rng: episode.rng.take().expect("checked above"),
            history: episode.history.clone(),
            images: episode.images.clone(),
        })
    }

    /// Gives back episode `id`'s noise stream after its chunk was `drawn`, or not (the
    /// request was refused, came too late or failed: then its observation may be sent again
    /// at the same timestep), unless the episode was reset or ended meanwhile.
    pub fn give_back(&self, id: &str, generation: u64, rng: ChaCha8Rng, drawn: bool) {
        if let Some(episode) = self.lock().get_mut(id) {
            if episode.generation == generation {
                episode.rng = Some(rng);
                episode.retry = !drawn;
            }
        }
    }

    fn push(&self, episode: &mut Episode, timestep: u64, obs: &Observed) -> Result<(), Status> {
        debug_assert_eq!(obs.frame.len(), self.obs_dim);
        debug_assert_eq!(obs.images.len(), self.cameras);
        if episode.retry && episode.last_timestep == Some(timestep) {
            // The same step again after an undrawn chunk: it replaces the newest frames.
            replace_newest(&mut episode.history, &obs.frame);
            for (history, frame) in episode.images.iter_mut().zip(&obs.images) {
                replace_newest(history, frame);
            }
            episode.retry = false;
            episode.touched = Instant::now();
            return Ok(());
        }
        if let Some(last) = episode.last_timestep {
            if timestep <= last {
                return Err(Status::invalid_argument(format!(
                    "timestep {timestep} is not after the episode's last observation ({last})"
                )));
            }
        }
        push_frame(&mut episode.history, &obs.frame, self.obs_horizon);
        for (history, frame) in episode.images.iter_mut().zip(&obs.images) {
            push_frame(history, frame, self.obs_horizon);
        }
        episode.last_timestep = Some(timestep);
        episode.retry = false;
        episode.touched = Instant::now();
        Ok(())
    }

    fn lock(&self) -> std::sync::MutexGuard<'_, HashMap<String, Episode>> {
        // A panic never happens while the table is locked (no policy code runs under it);
        // a poisoned lock would still hold consistent episodes.
        self.table.lock().unwrap_or_else(|p| p.into_inner())
    }
}

/// Shifts `frame` into a history of `horizon` frames like it (the first fills every slot).
fn push_frame<T: Copy>(history: &mut Vec<T>, frame: &[T], horizon: usize) {
    let d = frame.len();
    if history.is_empty() {
        *history = frame.repeat(horizon);
    } else {
        history.copy_within(d.., 0);
        let newest = history.len() - d;
        history[newest..].copy_from_slice(frame);
    }
}

/// Overwrites the newest frame of a history with `frame`.
fn replace_newest<T: Copy>(history: &mut [T], frame: &[T]) {
    let newest = history.len() - frame.len();
    history[newest..].copy_from_slice(frame);
}

fn check_id(id: &str) -> Result<(), Status> {
    if id.is_empty() {
        return Err(Status::invalid_argument("episode_id is empty"));
    }
    if id.len() > 256 {
        return Err(Status::invalid_argument(format!(
            "episode_id has {} bytes; at most 256",
            id.len()
        )));
    }
    Ok(())
}

fn never_reset(id: &str) -> Status {
    if id.is_empty() {
        return Status::invalid_argument("episode_id is empty");
    }
    Status::invalid_argument(format!(
        "episode_id {id:?} was never reset (call Reset first) or has ended"
    ))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn episodes() -> Episodes {
        Episodes::new(2, 3, 1, 2, Duration::from_secs(3600))
    }

    /// A frame of three values and a 1-pixel camera frame of its first value.
    fn obs(frame: [f32; 3]) -> Observed {
        Observed {
            frame: frame.to_vec(),
            images: vec![vec![frame[0] as u8; 3]],
        }
    }

    #[test]
    fn the_first_frame_fills_the_history_then_frames_shift_in() {
        let e = episodes();
        e.reset("a", 0, 0).unwrap();
        e.record("a", 0, &obs([1.0, 2.0, 3.0])).unwrap();
        let lent = e.record_and_lend("a", 1, &obs([4.0, 5.0, 6.0])).unwrap();
        assert_eq!(lent.history, [1.0, 2.0, 3.0, 4.0, 5.0, 6.0]);
        assert_eq!(lent.images, [vec![1, 1, 1, 4, 4, 4]]);
        e.reset("b", 0, 0).unwrap();
        let first = e.record_and_lend("b", 7, &obs([1.0, 2.0, 3.0])).unwrap();
        assert_eq!(first.history, [1.0, 2.0, 3.0, 1.0, 2.0, 3.0]);
    }

    #[test]
    fn a_lent_stream_blocks_a_second_chunk_until_given_back() {
        let e = episodes();
        e.reset("a", 5, 3).unwrap();
        let lent = e.record_and_lend("a", 0, &obs([0.0; 3])).unwrap();
        assert_eq!(lent.number, 3);
        let busy = e.record_and_lend("a", 1, &obs([0.0; 3])).err().unwrap();
        assert_eq!(busy.code(), tonic::Code::FailedPrecondition);
        e.give_back("a", lent.generation, lent.rng, true);
        assert!(e.record_and_lend("a", 2, &obs([0.0; 3])).is_ok());
    }

    #[test]
    fn an_undrawn_chunk_lets_its_observation_be_sent_again_once() {
        let e = episodes();
        e.reset("a", 0, 0).unwrap();
        e.record("a", 0, &obs([1.0, 1.0, 1.0])).unwrap();
        let refused = e.record_and_lend("a", 1, &obs([2.0, 2.0, 2.0])).unwrap();
        e.give_back("a", refused.generation, refused.rng, false);
        let again = e.record_and_lend("a", 1, &obs([3.0, 3.0, 3.0])).unwrap();
        assert_eq!(
            again.history,
            [1.0, 1.0, 1.0, 3.0, 3.0, 3.0],
            "replaced, not shifted"
        );
        e.give_back("a", again.generation, again.rng, true);
        let twice = e.record("a", 1, &obs([3.0, 3.0, 3.0])).unwrap_err();
        assert!(
            twice.message().contains("timestep 1 is not after"),
            "{twice}"
        );
    }

    #[test]
    fn a_stream_given_back_after_a_reset_is_dropped() {
        let e = episodes();
        e.reset("a", 0, 0).unwrap();
        let old = e.record_and_lend("a", 0, &obs([0.0; 3])).unwrap();
        e.reset("a", 0, 1).unwrap();
        e.give_back("a", old.generation, old.rng, true);
        let new = e.record_and_lend("a", 0, &obs([0.0; 3])).unwrap();
        assert_eq!(new.number, 1);
        assert_ne!(new.generation, old.generation);
    }

    #[test]
    fn bad_ids_timesteps_and_capacity_are_refused_by_name() {
        let e = episodes();
        let never = e.record("x", 0, &obs([0.0; 3])).unwrap_err();
        assert_eq!(never.code(), tonic::Code::InvalidArgument);
        assert!(never.message().contains("episode_id \"x\" was never reset"));
        assert!(e
            .reset("", 0, 0)
            .unwrap_err()
            .message()
            .contains("episode_id is empty"));
        e.reset("a", 0, 0).unwrap();
        e.record("a", 4, &obs([0.0; 3])).unwrap();
        let back = e.record("a", 4, &obs([0.0; 3])).unwrap_err();
        assert!(back.message().contains("timestep 4 is not after"), "{back}");
        e.reset("b", 0, 0).unwrap();
        let full = e.reset("c", 0, 0).unwrap_err();
        assert_eq!(full.code(), tonic::Code::ResourceExhausted);
        e.end("a").unwrap();
        e.reset("c", 0, 0).unwrap();
        assert_eq!(e.len(), 2);
    }
}

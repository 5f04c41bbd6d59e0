//! The policy worker: one thread owns the policy and answers chunk requests in batches.
//!
//! Requests wait in a bounded queue (a full queue refuses at once with `RESOURCE_EXHAUSTED`,
//! so memory never grows with load). When the worker is free it takes the first request
//! waiting, gathers whatever else arrives within the batching window, up to the largest
//! batch, and draws every chunk in one batched policy call: a request waits at most one window
//! for company, and a lone client's chunk is exactly the one it would get alone. A request
//! whose deadline has passed, or whose client has gone, is not drawn. A panic inside the
//! policy fails the requests of that one batch and the worker goes on.

use std::panic::AssertUnwindSafe;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::mpsc::{self, RecvTimeoutError, SyncSender, TrySendError};
use std::sync::Arc;
use std::time::{Duration, Instant};

use rand_chacha::ChaCha8Rng;
use tokio::sync::oneshot;
use tonic::Status;

use super::episodes::{Episodes, Lent};
use super::metrics::Metrics;
use crate::env::CameraView;
use crate::rollout::{ImageHistories, ObsBatch, Policy};

/// How requests are batched and queued.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Batching {
    /// How long the worker waits for more requests after the first before drawing.
    pub window: Duration,
    /// Rows of one policy call at most.
    pub max_batch: usize,
    /// Requests waiting at most; one more is refused.
    pub queue: usize,
}

impl Default for Batching {
    /// A 2 ms window, batches of up to 64, 256 requests waiting.
    fn default() -> Self {
        Self {
            window: Duration::from_millis(2),
            max_batch: 64,
            queue: 256,
        }
    }
}

/// A chunk drawn for a request.
#[derive(Debug)]
pub struct Drawn {
    /// `executed_steps × action_dim` values.
    pub actions: Vec<f32>,
    /// Rows of the policy call it came from.
    pub batch_size: usize,
}

/// One chunk request.
pub struct Job {
    /// The episode it is for, and what it took from it.
    pub episode: String,
    pub lent: Lent,
    pub deadline: Option<Instant>,
    pub reply: oneshot::Sender<Result<Drawn, Status>>,
}

/// The policy's shape, as the worker batches its inputs and checks its answers.
#[derive(Clone, Debug)]
pub struct Shape {
    pub obs_horizon: usize,
    pub obs_dim: usize,
    pub action_dim: usize,
    pub executed_steps: usize,
    /// The cameras it observes, in its order.
    pub cameras: Vec<CameraView>,
}

/// The handle to the worker thread: submit requests; dropping it closes the queue, and the
/// worker draws what is queued and stops.
pub struct Worker {
    queue: SyncSender<Job>,
    waiting: Arc<AtomicUsize>,
}

impl Worker {
    /// Starts the worker thread, which owns `policy` from now on.
    pub fn spawn(
        policy: Box<dyn Policy + Send>,
        shape: Shape,
        batching: Batching,
        episodes: Arc<Episodes>,
        metrics: Arc<Metrics>,
    ) -> Self {
        let (queue, jobs) = mpsc::sync_channel(batching.queue);
        let waiting = Arc::new(AtomicUsize::new(0));
        let state = Loop {
            policy,
            batching,
            episodes,
            metrics,
            waiting: waiting.clone(),
            frames: Vec::new(),
            images: vec![Vec::new(); shape.cameras.len()],
            actions: Vec::new(),
            shape,
        };
        // The loop runs on a rayon worker, as the `disco` binary runs every command: each
        // GEMM and fused op of the network splits its work with rayon, and from a plain
        // thread every such hand-off would put the caller to sleep and wake it again.
        std::thread::Builder::new()
            .name("disco-policy".into())
            .spawn(move || match rayon::ThreadPoolBuilder::new().build() {
                Ok(pool) => pool.install(|| state.run(jobs)),
                Err(_) => state.run(jobs),
            })
            .expect("the policy thread starts");
        Self { queue, waiting }
    }

    /// Queues `job`, or refuses it (and hands it back) when the queue is full.
    pub fn submit(&self, job: Job) -> Result<(), Box<(Status, Job)>> {
        self.waiting.fetch_add(1, Ordering::Relaxed);
        self.queue.try_send(job).map_err(|e| {
            let waiting = self.waiting.fetch_sub(1, Ordering::Relaxed) - 1;
            match e {
                TrySendError::Full(job) => Box::new((
                    Status::resource_exhausted(format!(
                        "the request queue is full ({waiting} waiting); retry later or raise --queue"
                    )),
                    job,
                )),
                TrySendError::Disconnected(job) => {
                    Box::new((Status::unavailable("the policy worker stopped"), job))
                }
            }
        })
    }

    /// Requests waiting now.
    pub fn waiting(&self) -> usize {
        self.waiting.load(Ordering::Relaxed)
    }
}

/// The worker thread's state; its buffers are reused from batch to batch.
struct Loop {
    policy: Box<dyn Policy + Send>,
    shape: Shape,
    batching: Batching,
    episodes: Arc<Episodes>,
    metrics: Arc<Metrics>,
    waiting: Arc<AtomicUsize>,
    frames: Vec<f32>,
    /// Per camera, every row's history, row after row.
    images: Vec<Vec<u8>>,
    actions: Vec<f32>,
}

impl Loop {
    fn run(mut self, jobs: mpsc::Receiver<Job>) {
        let mut batch = Vec::with_capacity(self.batching.max_batch);
        while let Ok(first) = jobs.recv() {
            self.took();
            batch.push(first);
            let until = Instant::now() + self.batching.window;
            while batch.len() < self.batching.max_batch {
                let left = until.saturating_duration_since(Instant::now());
                match jobs.recv_timeout(left) {
                    Ok(job) => {
                        self.took();
                        batch.push(job);
                    }
                    Err(RecvTimeoutError::Timeout | RecvTimeoutError::Disconnected) => break,
                }
            }
            self.draw(&mut batch);
        }
    }

    fn took(&self) {
        self.waiting.fetch_sub(1, Ordering::Relaxed);
    }

    /// Draws the chunks of `batch`'s live requests in one policy call and answers every
    /// request; empties `batch`.
    fn draw(&mut self, batch: &mut Vec<Job>) {
        let now = Instant::now();
        let (mut live, dropped): (Vec<Job>, Vec<Job>) = batch
            .drain(..)
            .partition(|j| !j.reply.is_closed() && j.deadline.is_none_or(|d| d > now));
        for job in dropped {
            let status =
                Status::deadline_exceeded("the deadline passed before the chunk was drawn");
            self.answer(job, Err(status));
        }
        if live.is_empty() {
            return;
        }
        let rows = live.len();
        self.frames.clear();
        self.images.iter_mut().for_each(Vec::clear);
        for job in &live {
            self.frames.extend_from_slice(&job.lent.history);
            for (all, history) in self.images.iter_mut().zip(&job.lent.images) {
                all.extend_from_slice(history);
            }
        }
        let episodes: Vec<u64> = live.iter().map(|j| j.lent.number).collect();
        let s = &self.shape;
        let obs = ObsBatch {
            images: ImageHistories {
                cameras: &s.cameras,
                rgb: &self.images,
                renders: rows,
            },
            ..ObsBatch::state(&self.frames, s.obs_horizon, s.obs_dim, &episodes)
        };
        let mut rngs: Vec<&mut ChaCha8Rng> = live.iter_mut().map(|j| &mut j.lent.rng).collect();
        self.actions.clear();
        let started = Instant::now();
        let (policy, actions) = (&mut self.policy, &mut self.actions);
        let called = std::panic::catch_unwind(AssertUnwindSafe(|| {
            policy.predict_action_chunk(&obs, &mut rngs, actions)
        }));
        self.metrics.observe_batch(rows, started.elapsed());
        let per_row = s.executed_steps * s.action_dim;
        let outcome = match called {
            Ok(Ok(())) if self.actions.len() == rows * per_row => Ok(()),
            Ok(Ok(())) => Err(Status::internal(format!(
                "the policy returned {} values for {rows} rows of {per_row}",
                self.actions.len()
            ))),
            Ok(Err(e)) => Err(Status::internal(format!("the policy failed: {e:#}"))),
            Err(panic) => {
                let what = panic
                    .downcast_ref::<&str>()
                    .map(|s| s.to_string())
                    .or_else(|| panic.downcast_ref::<String>().cloned())
                    .unwrap_or_else(|| "a panic".into());
                tracing::error!("the policy panicked on a batch of {rows}: {what}");
                Err(Status::internal(format!(
                    "the policy panicked on this batch ({what}); the server goes on"
                )))
            }
        };
        for (i, job) in live.into_iter().enumerate() {
            let result = outcome.clone().map(|()| Drawn {
                actions: self.actions[i * per_row..(i + 1) * per_row].to_vec(),
                batch_size: rows,
            });
            self.answer(job, result);
        }
    }

    /// Gives the episode its noise stream back and replies (the client may have gone).
    fn answer(&self, job: Job, result: Result<Drawn, Status>) {
        let drawn = result.is_ok();
        self.episodes
            .give_back(&job.episode, job.lent.generation, job.lent.rng, drawn);
        let _ = job.reply.send(result);
    }
}

//! The `disco.serve.v1.PolicyService` methods over the episode table and the policy worker.

use std::pin::Pin;
use std::sync::Arc;
use std::time::{Duration, Instant};

use disco_data::{OBS_ENV_STATE, OBS_STATE};
use disco_rpc::v1::policy_service_server::PolicyService;
use disco_rpc::v1::session_request::Kind;
use disco_rpc::v1::{
    ActionChunk, DescribeRequest, EndReply, EndRequest, Observation, ObserveReply, PolicyInfo,
    ResetReply, ResetRequest, SessionRequest,
};
use tokio::sync::{mpsc, oneshot, watch};
use tokio_stream::Stream;
use tonic::metadata::MetadataMap;
use tonic::{Request, Response, Status, Streaming};

use super::batcher::{Drawn, Job, Worker};
use super::episodes::{Episodes, Observed};
use super::images;
use super::metrics::Metrics;
use crate::env::ObsFeature;

/// What every call shares.
pub struct Shared {
    pub info: PolicyInfo,
    /// The policy's frame, feature by feature, and the features it reads (one it does not
    /// read may be left out of an observation: its values are zeros, never looked at).
    pub features: &'static [ObsFeature],
    pub reads: Vec<&'static str>,
    pub obs_dim: usize,
    /// The cameras it observes, in its order: name and side in pixels.
    pub cameras: Vec<(String, usize)>,
    /// The largest camera frame accepted, in pixels per side.
    pub max_image_side: u32,
    pub episodes: Arc<Episodes>,
    pub worker: Worker,
    pub metrics: Arc<Metrics>,
    /// Turns true when the server starts shutting down: sessions end.
    pub shutdown: watch::Receiver<bool>,
}

/// The service tonic serves.
#[derive(Clone)]
pub struct PolicyServer(pub Arc<Shared>);

impl Shared {
    /// `obs` as the policy's frame and camera frames, every part checked and a bad one named.
    fn observed(&self, obs: &Observation) -> Result<Observed, Status> {
        let mut frame = Vec::with_capacity(self.obs_dim);
        let mut env_state_in_frame = false;
        for feature in self.features {
            let (field, values) = match feature.name {
                OBS_STATE => ("state", &obs.state),
                OBS_ENV_STATE => {
                    env_state_in_frame = true;
                    ("environment_state", &obs.environment_state)
                }
                other => {
                    return Err(Status::internal(format!(
                        "the policy observes {other}, which the protocol cannot carry"
                    )))
                }
            };
            if values.is_empty() && !self.reads.contains(&feature.name) {
                frame.resize(frame.len() + feature.dim, 0.0);
                continue;
            }
            if values.len() != feature.dim {
                return Err(Status::invalid_argument(format!(
                    "{field} has {} values; the policy observes {} ({})",
                    values.len(),
                    feature.dim,
                    feature.name
                )));
            }
            if let Some(i) = values.iter().position(|v| !v.is_finite()) {
                return Err(Status::invalid_argument(format!(
                    "{field}[{i}] is {}; observations must be finite",
                    values[i]
                )));
            }
            frame.extend_from_slice(values);
        }
        if !env_state_in_frame && !obs.environment_state.is_empty() {
            return Err(Status::invalid_argument(format!(
                "environment_state has {} values; the policy observes none",
                obs.environment_state.len()
            )));
        }
        let images = self.camera_frames(obs)?;
        Ok(Observed { frame, images })
    }

    /// One RGB frame per camera the policy observes, in its order: each image within the size
    /// limit, decoded, of a camera the policy observes at its size, none missing or twice.
    fn camera_frames(&self, obs: &Observation) -> Result<Vec<Vec<u8>>, Status> {
        let mut frames: Vec<Option<Vec<u8>>> = vec![None; self.cameras.len()];
        for (i, img) in obs.images.iter().enumerate() {
            let field = format!("images[{i}]");
            let bad = |what: String| Status::invalid_argument(format!("{field}{what}"));
            let (height, width, rgb) = images::decode(img, self.max_image_side).map_err(bad)?;
            let Some(k) = self
                .cameras
                .iter()
                .position(|(name, _)| *name == img.camera)
            else {
                let observed = if self.cameras.is_empty() {
                    "no camera".to_string()
                } else {
                    let names: Vec<&str> = self.cameras.iter().map(|(n, _)| n.as_str()).collect();
                    names.join(", ")
                };
                return Err(bad(format!(
                    ".camera {:?} is not a camera the policy observes (it observes {observed})",
                    img.camera
                )));
            };
            let side = self.cameras[k].1;
            if (height, width) != (side, side) {
                return Err(bad(format!(
                    " is {height}×{width}; the policy observes {} at {side}×{side}",
                    img.camera
                )));
            }
            if frames[k].replace(rgb).is_some() {
                return Err(bad(format!(".camera {:?} appears twice", img.camera)));
            }
        }
        frames
            .into_iter()
            .zip(&self.cameras)
            .map(|(f, (name, _))| {
                f.ok_or_else(|| {
                    Status::invalid_argument(format!(
                        "images has no frame of camera {name:?} (the policy observes {})",
                        self.cameras
                            .iter()
                            .map(|(n, _)| n.as_str())
                            .collect::<Vec<_>>()
                            .join(", ")
                    ))
                })
            })
            .collect()
    }

    fn observe(&self, obs: &Observation) -> Result<ObserveReply, Status> {
        let observed = self.observed(obs)?;
        self.episodes
            .record(&obs.episode_id, obs.timestep, &observed)?;
        Ok(ObserveReply {
            timestep: obs.timestep,
        })
    }

    /// Records `obs` and queues its chunk; the receiver gets the drawn chunk.
    fn submit(
        &self,
        obs: &Observation,
        deadline: Option<Instant>,
    ) -> Result<oneshot::Receiver<Result<Drawn, Status>>, Status> {
        let observed = self.observed(obs)?;
        let lent = self
            .episodes
            .record_and_lend(&obs.episode_id, obs.timestep, &observed)?;
        let (reply, drawn) = oneshot::channel();
        let generation = lent.generation;
        let job = Job {
            episode: obs.episode_id.clone(),
            lent,
            deadline,
            reply,
        };
        if let Err(refused) = self.worker.submit(job) {
            let (status, job) = *refused;
            self.episodes
                .give_back(&job.episode, generation, job.lent.rng, false);
            return Err(status);
        }
        Ok(drawn)
    }

    /// The chunk for `obs`, answered by `deadline` or `DEADLINE_EXCEEDED`.
    async fn predict(
        &self,
        obs: Observation,
        received: Instant,
        deadline: Option<Instant>,
    ) -> Result<ActionChunk, Status> {
        let drawn = self.submit(&obs, deadline)?;
        let drawn = match deadline {
            Some(d) => tokio::time::timeout_at(d.into(), drawn)
                .await
                .map_err(|_| {
                    Status::deadline_exceeded("the chunk was not ready by the deadline")
                })?,
            None => drawn.await,
        }
        .map_err(|_| Status::unavailable("the policy worker stopped"))??;
        Ok(self.chunk(obs, drawn, received))
    }

    /// The reply for `obs`'s drawn chunk; its latency is counted from `received`.
    fn chunk(&self, obs: Observation, drawn: Drawn, received: Instant) -> ActionChunk {
        let latency = received.elapsed();
        self.metrics.observe_chunk(latency);
        ActionChunk {
            episode_id: obs.episode_id,
            timestep: obs.timestep,
            action_dim: self.info.action_dim,
            actions: drawn.actions,
            timestamp: obs.timestamp,
            server_latency_us: latency.as_micros() as u64,
            batch_size: drawn.batch_size as u32,
        }
    }

    /// Counts a call's outcome and passes it on.
    fn counted<T>(&self, method: &str, result: Result<T, Status>) -> Result<Response<T>, Status> {
        let code = result
            .as_ref()
            .map_or_else(Status::code, |_| tonic::Code::Ok);
        self.metrics.count(method, code);
        result.map(Response::new)
    }
}

/// The deadline a call's `grpc-timeout` header sets, from `now`, less a margin (a tenth of
/// the timeout, 2 to 50 ms): tonic's own timer on the same header started a little earlier and
/// answers `CANCELLED`; ours answers first, with the code gRPC specifies, `DEADLINE_EXCEEDED`
/// (unless the handler started later than the margin, on a loaded machine).
pub fn deadline(metadata: &MetadataMap, now: Instant) -> Option<Instant> {
    let value = metadata.get("grpc-timeout")?.to_str().ok()?;
    let (digits, unit) = value.split_at(value.len().checked_sub(1)?);
    let n: u64 = digits.parse().ok()?;
    let timeout = match unit {
        "H" => Duration::from_secs(n * 3600),
        "M" => Duration::from_secs(n * 60),
        "S" => Duration::from_secs(n),
        "m" => Duration::from_millis(n),
        "u" => Duration::from_micros(n),
        "n" => Duration::from_nanos(n),
        _ => return None,
    };
    let margin = (timeout / 10).clamp(Duration::from_millis(2), Duration::from_millis(50));
    Some(now + timeout.saturating_sub(margin))
}

type ChunkStream = Pin<Box<dyn Stream<Item = Result<ActionChunk, Status>> + Send>>;

#[tonic::async_trait]
impl PolicyService for PolicyServer {
    async fn describe(&self, _: Request<DescribeRequest>) -> Result<Response<PolicyInfo>, Status> {
        self.0.counted("Describe", Ok(self.0.info.clone()))
    }

    async fn reset(&self, request: Request<ResetRequest>) -> Result<Response<ResetReply>, Status> {
        let r = request.into_inner();
        let result = self.0.episodes.reset(&r.episode_id, r.seed, r.episode);
        self.0.counted("Reset", result.map(|()| ResetReply {}))
    }

    async fn observe(
        &self,
        request: Request<Observation>,
    ) -> Result<Response<ObserveReply>, Status> {
        let result = self.0.observe(request.get_ref());
        self.0.counted("Observe", result)
    }

    async fn predict_chunk(
        &self,
        request: Request<Observation>,
    ) -> Result<Response<ActionChunk>, Status> {
        let received = Instant::now();
        let deadline = deadline(request.metadata(), received);
        let result = self
            .0
            .predict(request.into_inner(), received, deadline)
            .await;
        self.0.counted("PredictChunk", result)
    }

    type SessionStream = ChunkStream;

    async fn session(
        &self,
        request: Request<Streaming<SessionRequest>>,
    ) -> Result<Response<ChunkStream>, Status> {
        let mut inbound = request.into_inner();
        let (chunks, out) = mpsc::channel(64);
        let shared = self.0.clone();
        tokio::spawn(async move {
            let mut shutdown = shared.shutdown.clone();
            loop {
                let message = tokio::select! {
                    m = inbound.message() => m,
                    _ = async { shutdown.wait_for(|stopping| *stopping).await.map(drop) } => {
                        let bye = Status::unavailable("the server is shutting down");
                        let _ = chunks.send(Err(bye)).await;
                        break;
                    }
                };
                // The client closed its side, or went away: in-flight chunks still answer.
                let Ok(Some(message)) = message else { break };
                if let Err(status) = session_step(&shared, message, &chunks) {
                    shared.metrics.count("Session", status.code());
                    let _ = chunks.send(Err(status)).await;
                    break;
                }
            }
        });
        self.0.metrics.count("Session", tonic::Code::Ok);
        Ok(Response::new(Box::pin(
            tokio_stream::wrappers::ReceiverStream::new(out),
        )))
    }

    async fn end_episode(
        &self,
        request: Request<EndRequest>,
    ) -> Result<Response<EndReply>, Status> {
        let result = self.0.episodes.end(&request.get_ref().episode_id);
        self.0.counted("EndEpisode", result.map(|()| EndReply {}))
    }
}

/// One message of a session, applied in order; a chunk request is answered when drawn.
fn session_step(
    shared: &Arc<Shared>,
    message: SessionRequest,
    chunks: &mpsc::Sender<Result<ActionChunk, Status>>,
) -> Result<(), Status> {
    match message.kind {
        None => Err(Status::invalid_argument(
            "kind is not set (reset, observe or predict)",
        )),
        Some(Kind::Reset(r)) => shared.episodes.reset(&r.episode_id, r.seed, r.episode),
        Some(Kind::Observe(obs)) => shared.observe(&obs).map(drop),
        Some(Kind::Predict(obs)) => {
            let received = Instant::now();
            // Checked and recorded now, in stream order; drawn in the background.
            let pending = shared.submit(&obs, None)?;
            let (shared, chunks) = (shared.clone(), chunks.clone());
            tokio::spawn(async move {
                let result = match pending.await {
                    Ok(Ok(drawn)) => Ok(shared.chunk(obs, drawn, received)),
                    Ok(Err(status)) => Err(status),
                    Err(_) => Err(Status::unavailable("the policy worker stopped")),
                };
                let _ = chunks.send(result).await;
            });
            Ok(())
        }
    }
}

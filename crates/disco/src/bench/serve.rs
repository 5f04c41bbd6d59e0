//! `disco bench serve`: N robot clients at a fixed control rate against a running
//! `disco serve`, each on its own connection and episode. A synchronous client (`--client
//! sync`, `disco.RemotePolicy`) sends `Observe` on most ticks and waits on `PredictChunk`
//! whenever its action queue runs dry, so a chunk slower than a tick costs it ticks; an
//! asynchronous one (`--client async`, `disco.RobotClient`) streams every tick's observation
//! on a session and asks for the next chunk while half a chunk is still queued, so it keeps
//! its rate as long as a chunk comes back within the queued actions' time. It reports the
//! chunk round trip p50 / p99, the achieved rate (ticks with an action to execute, per
//! second), starved ticks, and the batch sizes the server drew the chunks in. The clients are
//! tasks on one thread, so the load generator takes little of the machine it shares.

use std::time::{Duration, Instant};

use anyhow::{Context, Result};
use disco_rpc::v1::policy_service_client::PolicyServiceClient;
use disco_rpc::v1::{DescribeRequest, Observation, ResetRequest};
use serde::Serialize;
use tonic::transport::{Channel, Endpoint};

/// What `disco bench serve` measures.
#[derive(Clone, Debug)]
pub struct ServeBenchSpec {
    /// `host:port` of the server.
    pub addr: String,
    /// Client counts, each its own run.
    pub clients: Vec<usize>,
    /// Control steps per second of each client.
    pub hz: f64,
    /// Seconds each run lasts.
    pub seconds: f64,
    /// The server's bearer token.
    pub token: Option<String>,
    /// How the clients step.
    pub mode: ClientMode,
    /// An asynchronous client asks for the next chunk when at most this fraction of a chunk
    /// is still queued (LeRobot's `chunk_size_threshold`): 1 asks as soon as a chunk starts,
    /// so a chunk's whole execution time hides the next one's latency.
    pub threshold: f64,
}

/// How a benchmark client steps (see the module documentation).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum ClientMode {
    Sync,
    Async,
}

/// One run's figures.
#[derive(Clone, Debug, Serialize)]
pub struct ServeLoad {
    pub mode: ClientMode,
    pub threshold: f64,
    pub clients: usize,
    pub hz: f64,
    pub seconds: f64,
    pub chunks: usize,
    pub p50_ms: f64,
    pub p99_ms: f64,
    pub max_ms: f64,
    /// Control steps per second each client executed an action in, mean over clients.
    pub rate_hz: f64,
    /// Ticks a client had no action for (waiting on a chunk), over all ticks; the first
    /// chunk of each episode is always waited for.
    pub starved: f64,
    /// Rows of the policy call each chunk came from, mean over chunks.
    pub mean_batch: f64,
}

/// One client's record.
#[derive(Default)]
struct Stepped {
    steps: usize,
    ticks: usize,
    elapsed: f64,
    latencies_ms: Vec<f64>,
    batches: Vec<u32>,
}

/// Runs every client count of `spec` in turn; prints one line and returns one record each.
pub fn run_serve_bench(spec: &ServeBenchSpec) -> Result<Vec<ServeLoad>> {
    let runtime = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()?;
    runtime.block_on(async {
        let mut out = Vec::new();
        for &n in &spec.clients {
            let load = load(spec, n).await?;
            crate::say!(
                "{n} clients at {} Hz: p50 {:.1} ms, p99 {:.1} ms, rate {:.1} Hz, batch {:.2}",
                spec.hz,
                load.p50_ms,
                load.p99_ms,
                load.rate_hz,
                load.mean_batch
            );
            out.push(load);
        }
        Ok(out)
    })
}

async fn connect(spec: &ServeBenchSpec) -> Result<PolicyServiceClient<Channel>> {
    let channel = Endpoint::from_shared(format!("http://{}", spec.addr))?
        .connect()
        .await
        .with_context(|| format!("cannot reach {} (--addr)", spec.addr))?;
    Ok(PolicyServiceClient::new(channel))
}

fn request<T>(message: T, token: Option<&str>) -> tonic::Request<T> {
    let mut request = tonic::Request::new(message);
    if let Some(token) = token {
        let value = format!("Bearer {token}").parse().expect("an ASCII token");
        request
            .metadata_mut()
            .insert(disco_rpc::AUTHORIZATION, value);
    }
    request
}

async fn load(spec: &ServeBenchSpec, n: usize) -> Result<ServeLoad> {
    let token = spec.token.as_deref();
    let info = connect(spec)
        .await?
        .describe(request(DescribeRequest {}, token))
        .await?
        .into_inner();
    let tasks: Vec<_> = (0..n)
        .map(|i| {
            let (spec, info) = (spec.clone(), info.clone());
            tokio::spawn(async move {
                match spec.mode {
                    ClientMode::Sync => sync_client(&spec, &info, n, i).await,
                    ClientMode::Async => async_client(&spec, &info, n, i).await,
                }
            })
        })
        .collect();
    let mut stepped = Vec::with_capacity(n);
    for task in tasks {
        stepped.push(task.await??);
    }
    let mut latencies: Vec<f64> = stepped
        .iter()
        .flat_map(|s| s.latencies_ms.clone())
        .collect();
    latencies.sort_by(f64::total_cmp);
    let pick = |q: f64| latencies[((latencies.len() - 1) as f64 * q).round() as usize];
    let batches: Vec<u32> = stepped.iter().flat_map(|s| s.batches.clone()).collect();
    let ticks: usize = stepped.iter().map(|s| s.ticks).sum();
    let executed: usize = stepped.iter().map(|s| s.steps).sum();
    Ok(ServeLoad {
        mode: spec.mode,
        threshold: spec.threshold,
        clients: n,
        hz: spec.hz,
        seconds: spec.seconds,
        chunks: latencies.len(),
        p50_ms: pick(0.5),
        p99_ms: pick(0.99),
        max_ms: pick(1.0),
        rate_hz: stepped
            .iter()
            .map(|s| s.steps as f64 / s.elapsed)
            .sum::<f64>()
            / n as f64,
        starved: (ticks - executed) as f64 / ticks.max(1) as f64,
        mean_batch: batches.iter().map(|&b| b as f64).sum::<f64>() / batches.len().max(1) as f64,
    })
}

/// Client `i` of `n`'s episode and the frame it sends at every tick: small distinct values
/// (the policy's cost does not depend on them), split into the served features.
struct Episode {
    id: String,
    number: u64,
    state: Vec<f32>,
    env_state: Vec<f32>,
}

impl Episode {
    fn new(info: &disco_rpc::PolicyInfo, n: usize, i: usize) -> Self {
        let dims: Vec<usize> = info.features.iter().map(|f| f.dim as usize).collect();
        let value = |k: usize| ((i * 31 + k) % 17) as f32 * 0.01;
        Self {
            id: format!("bench-{n}-{i}"),
            number: i as u64,
            state: (0..dims.first().copied().unwrap_or(0)).map(value).collect(),
            env_state: (0..dims.get(1).copied().unwrap_or(0)).map(value).collect(),
        }
    }

    fn reset(&self) -> ResetRequest {
        ResetRequest {
            episode_id: self.id.clone(),
            seed: 0,
            episode: self.number,
        }
    }

    /// Its observation at timestep `t`.
    fn at(&self, t: u64) -> Observation {
        Observation {
            episode_id: self.id.clone(),
            timestep: t,
            state: self.state.clone(),
            environment_state: self.env_state.clone(),
            ..Observation::default()
        }
    }
}

fn ticker(hz: f64) -> tokio::time::Interval {
    let mut ticks = tokio::time::interval(Duration::from_secs_f64(1.0 / hz));
    ticks.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
    ticks
}

/// A synchronous client: a tick that needs a chunk waits for it.
async fn sync_client(
    spec: &ServeBenchSpec,
    info: &disco_rpc::PolicyInfo,
    n: usize,
    i: usize,
) -> Result<Stepped> {
    let token = spec.token.as_deref();
    let mut service = connect(spec).await?;
    let episode = Episode::new(info, n, i);
    service.reset(request(episode.reset(), token)).await?;
    let mut ticks = ticker(spec.hz);
    let (start, k) = (Instant::now(), info.n_action_steps.max(1) as u64);
    let mut stepped = Stepped::default();
    let mut t = 0u64;
    while start.elapsed().as_secs_f64() < spec.seconds {
        ticks.tick().await;
        let obs = episode.at(t);
        if t.is_multiple_of(k) {
            let sent = Instant::now();
            let chunk = service
                .predict_chunk(request(obs, token))
                .await?
                .into_inner();
            stepped
                .latencies_ms
                .push(sent.elapsed().as_secs_f64() * 1e3);
            stepped.batches.push(chunk.batch_size);
        } else {
            service.observe(request(obs, token)).await?;
        }
        t += 1;
        stepped.steps += 1;
    }
    // Its ticks are the steps a 30 Hz clock would have given it.
    stepped.elapsed = start.elapsed().as_secs_f64();
    stepped.ticks = (stepped.elapsed * spec.hz).round() as usize;
    stepped.steps = stepped.steps.min(stepped.ticks);
    Ok(stepped)
}

/// An asynchronous client: every tick's observation streams on a session, and the next
/// chunk is asked for while `threshold` of a chunk is still queued.
async fn async_client(
    spec: &ServeBenchSpec,
    info: &disco_rpc::PolicyInfo,
    n: usize,
    i: usize,
) -> Result<Stepped> {
    use disco_rpc::v1::{session_request::Kind, SessionRequest};
    let token = spec.token.as_deref();
    let mut service = connect(spec).await?;
    let episode = Episode::new(info, n, i);
    let (send, outgoing) = tokio::sync::mpsc::channel(64);
    let stream = tokio_stream::wrappers::ReceiverStream::new(outgoing);
    let mut replies = service.session(request(stream, token)).await?.into_inner();
    send.send(SessionRequest {
        kind: Some(Kind::Reset(episode.reset())),
    })
    .await?;
    let mut ticks = ticker(spec.hz);
    let (start, k) = (Instant::now(), info.n_action_steps.max(1) as u64);
    let mut stepped = Stepped::default();
    // The robot is at timestep `t`, with actions queued for the timesteps before `covered`,
    // a chunk in flight since `asked`, and `t`'s observation sent or not. A tick executes
    // action `t` when it is queued; otherwise the robot waits (a starved tick) and its
    // timestep stays, as LeRobot's async robot client does.
    let (mut t, mut covered, mut asked, mut observed) = (0u64, 0u64, None::<Instant>, false);
    while start.elapsed().as_secs_f64() < spec.seconds {
        tokio::select! {
            _ = ticks.tick() => {
                stepped.ticks += 1;
                if !observed {
                    let queued = covered.saturating_sub(t) as f64;
                    let predict = asked.is_none() && queued <= spec.threshold * k as f64;
                    let obs = episode.at(t);
                    let kind = if predict { Kind::Predict(obs) } else { Kind::Observe(obs) };
                    send.send(SessionRequest { kind: Some(kind) }).await?;
                    if predict {
                        asked = Some(Instant::now());
                    }
                    observed = true;
                }
                if t < covered {
                    stepped.steps += 1;
                    t += 1;
                    observed = false;
                }
            }
            reply = replies.message() => {
                let chunk = reply?.context("the session ended")?;
                if let Some(sent) = asked.take() {
                    stepped.latencies_ms.push(sent.elapsed().as_secs_f64() * 1e3);
                }
                stepped.batches.push(chunk.batch_size);
                covered = covered.max(chunk.timestep + k);
            }
        }
    }
    stepped.elapsed = start.elapsed().as_secs_f64();
    Ok(stepped)
}

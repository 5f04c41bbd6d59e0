//! `disco serve`: a loaded policy (unguided, or DynaGuide-steered: the same policy objects
//! the library and the Python package step) behind the gRPC service `disco.serve.v1`
//! (`crates/disco-rpc/proto/`), for robots that stream observations and execute chunks.
//!
//! One worker thread owns the policy and draws chunks in batches across clients
//! ([`Batching`]); the async side (tonic on tokio) checks each request, keeps every episode's
//! observation history and never runs policy code. Beside the policy service, on
//! the same port: the standard `grpc.health.v1` health service and, over HTTP/1.1, Prometheus
//! metrics at `GET /metrics`. It binds to loopback unless told otherwise; `--token-file`
//! requires a bearer token on every policy call and metrics scrape (health stays open for
//! orchestrators' probes, which carry no credentials); TLS (rustls) from a certificate and key.
//! SIGTERM or Ctrl-C stops accepting, ends the streaming sessions, answers what is in flight
//! and exits 0.

mod auth;
mod batcher;
mod episodes;
mod images;
mod metrics;
mod service;

use std::future::Future;
use std::net::SocketAddr;
use std::path::PathBuf;
use std::sync::Arc;
use std::time::Duration;

use anyhow::{bail, Context, Result};
use disco_nn::WeightPrecision;
use disco_rpc::v1::policy_service_server::PolicyServiceServer;
use disco_rpc::v1::{Camera, Feature, PolicyInfo};
use tokio::sync::watch;
use tonic::service::interceptor::InterceptedService;
use tonic::transport::{Identity, ServerTlsConfig};

pub use auth::Token;
pub use batcher::Batching;

use crate::deploy::{self, Loaded, Target};
use crate::guidance::Steering;
use auth::Gate;
use batcher::{Shape, Worker};
use episodes::Episodes;
use metrics::Metrics;
use service::{PolicyServer, Shared};

/// A certificate chain and its private key, PEM files.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct TlsFiles {
    pub cert: PathBuf,
    pub key: PathBuf,
}

/// How the server listens and what it accepts.
#[derive(Clone, Debug, PartialEq)]
pub struct ServeSpec {
    pub addr: SocketAddr,
    pub batching: Batching,
    /// The largest request or reply, in bytes; a larger one is refused by tonic.
    pub max_message_bytes: usize,
    /// Episodes open at once at most.
    pub max_episodes: usize,
    /// An episode untouched this long may be dropped to make room for a new one.
    pub episode_idle: Duration,
    /// The largest camera frame accepted, pixels per side.
    pub max_image_side: u32,
    /// A file holding the bearer token every call must carry.
    pub token_file: Option<PathBuf>,
    pub tls: Option<TlsFiles>,
}

/// The port `disco serve` listens on by default.
pub const DEFAULT_PORT: u16 = 50051;

impl Default for ServeSpec {
    /// Loopback port 50051, [`Batching::default`], 4 MiB messages, 4096 episodes idle after
    /// 10 minutes, frames up to 1024 pixels a side, no token, no TLS.
    fn default() -> Self {
        Self {
            addr: SocketAddr::from(([127, 0, 0, 1], DEFAULT_PORT)),
            batching: Batching::default(),
            max_message_bytes: 4 << 20,
            max_episodes: 4096,
            episode_idle: Duration::from_secs(600),
            max_image_side: 1024,
            token_file: None,
            tls: None,
        }
    }
}

impl ServeSpec {
    /// Every setting in its range, a bad one named by its flag.
    pub fn check(&self) -> Result<()> {
        let b = &self.batching;
        if b.max_batch == 0 {
            bail!("--max-batch must be at least 1");
        }
        if b.queue == 0 {
            bail!("--queue must be at least 1");
        }
        if self.max_message_bytes < 1024 {
            bail!(
                "--max-message-bytes {} is too small for one observation (at least 1024)",
                self.max_message_bytes
            );
        }
        if self.max_episodes == 0 {
            bail!("--max-episodes must be at least 1");
        }
        Ok(())
    }
}

/// A server bound to its address, not yet serving.
pub struct Server {
    listener: tokio::net::TcpListener,
    shared: Arc<Shared>,
    gate: Gate,
    tls: Option<Identity>,
    max_message_bytes: usize,
    stopping: watch::Sender<bool>,
}

impl Server {
    /// Binds `spec.addr` for `loaded` (a state or an image policy; a guide that renders its
    /// own camera, an image-modality DynaGuide, is refused) and starts its policy worker.
    pub async fn bind(loaded: Loaded, spec: &ServeSpec) -> Result<Self> {
        spec.check()?;
        let Loaded { policy, meta } = loaded;
        let io = policy.io();
        if io.current_view.is_some() {
            bail!(
                "{}: an image-modality guide renders its own view of the scene at every call; disco serve serves state-modality guides",
                meta.label
            );
        }
        let cameras: Vec<(String, usize)> = io
            .cameras
            .iter()
            .map(|c| {
                let name = meta.camera_names.get(c.index).copied().unwrap_or("camera");
                (name.to_string(), c.size)
            })
            .collect();
        let gate = Gate(match &spec.token_file {
            Some(path) => Some(Arc::new(Token::read(path)?)),
            None => None,
        });
        let tls = match &spec.tls {
            Some(files) => Some(identity(files)?),
            None => None,
        };
        let info = PolicyInfo {
            protocol: disco_rpc::PROTOCOL.to_string(),
            label: meta.label.clone(),
            checkpoint_step: meta.step,
            guided: meta.label.ends_with("+dynaguide"),
            features: meta
                .observed
                .iter()
                .map(|f| Feature {
                    name: f.name.to_string(),
                    dim: f.dim as u32,
                })
                .collect(),
            cameras: cameras
                .iter()
                .map(|(name, side)| Camera {
                    name: name.clone(),
                    height: *side as u32,
                    width: *side as u32,
                })
                .collect(),
            action_dim: meta.action_dim as u32,
            n_obs_steps: io.obs_horizon as u32,
            n_action_steps: io.executed_steps as u32,
            horizon: meta.horizon as u32,
            max_batch: spec.batching.max_batch as u32,
        };
        let episodes = Arc::new(Episodes::new(
            io.obs_horizon,
            meta.obs_dim,
            cameras.len(),
            spec.max_episodes,
            spec.episode_idle,
        ));
        let metrics = Arc::new(Metrics::new());
        let shape = Shape {
            obs_horizon: io.obs_horizon,
            obs_dim: meta.obs_dim,
            action_dim: meta.action_dim,
            executed_steps: io.executed_steps,
            cameras: io.cameras.clone(),
        };
        let worker = Worker::spawn(
            policy,
            shape,
            spec.batching,
            episodes.clone(),
            metrics.clone(),
        );
        let (stopping, shutdown) = watch::channel(false);
        let listener = tokio::net::TcpListener::bind(spec.addr)
            .await
            .with_context(|| format!("cannot listen on {} (--addr)", spec.addr))?;
        let shared = Arc::new(Shared {
            info,
            features: meta.features,
            reads: meta.observed.iter().map(|f| f.name).collect(),
            obs_dim: meta.obs_dim,
            cameras,
            max_image_side: spec.max_image_side,
            episodes,
            worker,
            metrics,
            shutdown,
        });
        Ok(Self {
            listener,
            shared,
            gate,
            tls,
            max_message_bytes: spec.max_message_bytes,
            stopping,
        })
    }

    /// The address it listens on (the port chosen when `addr` asked for port 0).
    pub fn local_addr(&self) -> SocketAddr {
        self.listener
            .local_addr()
            .expect("a bound listener has an address")
    }

    /// What the server says it serves.
    pub fn info(&self) -> &PolicyInfo {
        &self.shared.info
    }

    /// Serves until `shutdown` resolves, then stops accepting, ends the sessions, answers the
    /// calls in flight and returns.
    pub async fn run(self, shutdown: impl Future<Output = ()> + Send + 'static) -> Result<()> {
        let Self {
            listener,
            shared,
            gate,
            tls,
            max_message_bytes,
            stopping,
        } = self;
        let (health, health_service) = tonic_health::server::health_reporter();
        health
            .set_serving::<PolicyServiceServer<PolicyServer>>()
            .await;
        let policy = PolicyServiceServer::new(PolicyServer(shared.clone()))
            .max_decoding_message_size(max_message_bytes)
            .max_encoding_message_size(max_message_bytes);
        let routes = tonic::service::Routes::new(InterceptedService::new(policy, gate.clone()))
            .add_service(health_service);
        let scrape = shared.clone();
        let router = routes.into_axum_router().route(
            "/metrics",
            axum::routing::get(move |headers: axum::http::HeaderMap| async move {
                let authorization = headers.get(disco_rpc::AUTHORIZATION).map(|v| v.as_bytes());
                if !gate.admits(authorization) {
                    let status = axum::http::StatusCode::UNAUTHORIZED;
                    return (
                        status,
                        [("content-type", "text/plain")],
                        "bearer token required\n".to_string(),
                    );
                }
                let text = scrape
                    .metrics
                    .render(scrape.worker.waiting(), scrape.episodes.len());
                (
                    axum::http::StatusCode::OK,
                    [("content-type", metrics::CONTENT_TYPE)],
                    text,
                )
            }),
        );
        let mut builder = tonic::transport::Server::builder().accept_http1(true);
        if let Some(identity) = tls {
            builder = builder
                .tls_config(ServerTlsConfig::new().identity(identity))
                .context("TLS configuration (--tls-cert, --tls-key)")?;
        }
        // No Nagle delay: a chunk reply is one small write that must leave at once (with it, a
        // round trip gains ~40 ms against the client's delayed ACK).
        let incoming = tonic::transport::server::TcpIncoming::from(listener)
            .with_nodelay(Some(true))
            .with_keepalive(Some(Duration::from_secs(30)));
        let stop = async move {
            shutdown.await;
            crate::say!("shutting down: no new calls; sessions end; calls in flight are answered");
            health
                .set_not_serving::<PolicyServiceServer<PolicyServer>>()
                .await;
            let _ = stopping.send(true);
        };
        builder
            .add_routes(tonic::service::Routes::from(router))
            .serve_with_incoming_shutdown(incoming, stop)
            .await
            .context("the server failed")?;
        Ok(())
    }
}

fn identity(files: &TlsFiles) -> Result<Identity> {
    let read = |path: &PathBuf, what: &str| {
        std::fs::read(path)
            .with_context(|| format!("{}: cannot read the TLS {what}", path.display()))
    };
    Ok(Identity::from_pem(
        read(&files.cert, "certificate")?,
        read(&files.key, "key")?,
    ))
}

/// What `disco serve` loads and how it serves it.
#[derive(Clone, Debug)]
pub struct ServePolicySpec {
    /// A policy run directory or checkpoint sidecar.
    pub policy: PathBuf,
    pub target: Target,
    pub steering: Steering,
    pub executed_steps: Option<usize>,
    /// How the policy stores its convolution kernels while it samples.
    pub weights: WeightPrecision,
    pub serve: ServeSpec,
}

/// Loads the policy and serves it until SIGTERM or Ctrl-C. Its first report line names the
/// address it listens on.
pub fn run_serve(spec: &ServePolicySpec, device: &disco_nn::burn::tensor::Device) -> Result<()> {
    spec.serve.check()?;
    let loaded = deploy::load(
        &spec.policy,
        &spec.target,
        &spec.steering,
        spec.executed_steps,
        spec.weights,
        device,
    )?;
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
        .context("the server's runtime")?;
    runtime.block_on(async {
        let server = Server::bind(loaded, &spec.serve).await?;
        let info = server.info();
        let scheme = if spec.serve.tls.is_some() {
            "https"
        } else {
            "http"
        };
        crate::say!(
            "disco serve: {} (n_obs_steps {}, n_action_steps {}) on {scheme}://{}",
            info.label,
            info.n_obs_steps,
            info.n_action_steps,
            server.local_addr()
        );
        server.run(stop_signal()).await
    })
}

/// Resolves on SIGTERM or Ctrl-C.
async fn stop_signal() {
    #[cfg(unix)]
    {
        let mut term = tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate())
            .expect("a SIGTERM handler installs");
        tokio::select! {
            _ = term.recv() => {}
            _ = tokio::signal::ctrl_c() => {}
        }
    }
    #[cfg(not(unix))]
    let _ = tokio::signal::ctrl_c().await;
}

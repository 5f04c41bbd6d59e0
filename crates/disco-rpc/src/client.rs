//! A blocking client of the policy service: each call waits for its reply, [`Session`]s run
//! in the background on the client's runtime, and [`Client::predict_chunks`] sends several
//! episodes' observations at once so the server can batch them into one policy call.

use std::sync::{mpsc, Arc, Mutex};
use std::time::Duration;

use tokio::runtime::Runtime;
use tokio_stream::StreamExt;
use tonic::metadata::{Ascii, MetadataValue};
use tonic::service::interceptor::InterceptedService;
use tonic::service::Interceptor;
use tonic::transport::{Certificate, Channel, ClientTlsConfig, Endpoint};
use tonic::{Request, Status};

use crate::v1::policy_service_client::PolicyServiceClient;
use crate::v1::{
    ActionChunk, DescribeRequest, EndRequest, Observation, PolicyInfo, ResetRequest, SessionRequest,
};

/// How to reach a server.
#[derive(Clone, Debug, Default)]
pub struct ConnectOptions {
    /// The bearer token the server was started with (`--token-file`).
    pub token: Option<String>,
    /// A PEM certificate to trust: connects with TLS (the server's `--tls-cert`, or its CA).
    pub ca_cert: Option<Vec<u8>>,
    /// The name the server's certificate is checked against (default: the address's host).
    pub domain: Option<String>,
    /// A deadline for each call (sent as `grpc-timeout`; the server honours it).
    pub timeout: Option<Duration>,
    /// The largest reply accepted, in bytes (default: tonic's 4 MiB).
    pub max_message_bytes: Option<usize>,
}

/// Adds the bearer token to every call.
#[derive(Clone)]
struct Bearer(Option<MetadataValue<Ascii>>);

impl Interceptor for Bearer {
    fn call(&mut self, mut request: Request<()>) -> Result<Request<()>, Status> {
        if let Some(token) = &self.0 {
            request
                .metadata_mut()
                .insert(crate::AUTHORIZATION, token.clone());
        }
        Ok(request)
    }
}

type Service = PolicyServiceClient<InterceptedService<Channel, Bearer>>;

/// A connection to a policy server, and what the server said it serves.
pub struct Client {
    runtime: Arc<Runtime>,
    service: Service,
    info: PolicyInfo,
    timeout: Option<Duration>,
}

impl Client {
    /// Connects to `addr` (`host:port`, or a `http://` / `https://` URI) and asks what it
    /// serves. Fails with `UNAVAILABLE` when nothing answers, `UNAUTHENTICATED` on a wrong
    /// token.
    pub fn connect(addr: &str, options: ConnectOptions) -> Result<Self, Status> {
        let runtime = tokio::runtime::Builder::new_multi_thread()
            .worker_threads(1)
            .enable_all()
            .build()
            .map_err(|e| Status::internal(format!("client runtime: {e}")))?;
        let tls = options.ca_cert.is_some();
        let uri = if addr.contains("://") {
            addr.to_string()
        } else {
            format!("{}://{addr}", if tls { "https" } else { "http" })
        };
        let bad = |e: &dyn std::fmt::Display| Status::invalid_argument(format!("{addr}: {e}"));
        let mut endpoint = Endpoint::from_shared(uri).map_err(|e| bad(&e))?;
        if let Some(pem) = &options.ca_cert {
            let mut config = ClientTlsConfig::new().ca_certificate(Certificate::from_pem(pem));
            if let Some(domain) = &options.domain {
                config = config.domain_name(domain.clone());
            }
            endpoint = endpoint.tls_config(config).map_err(|e| bad(&e))?;
        }
        let token = options
            .token
            .as_ref()
            .map(|t| format!("Bearer {t}").parse::<MetadataValue<Ascii>>())
            .transpose()
            .map_err(|_| Status::invalid_argument("the token must be printable ASCII"))?;
        let channel = runtime
            .block_on(endpoint.connect())
            .map_err(|e| Status::unavailable(format!("{addr}: {}", source_chain(&e))))?;
        let mut service = PolicyServiceClient::with_interceptor(channel, Bearer(token));
        if let Some(limit) = options.max_message_bytes {
            service = service.max_decoding_message_size(limit);
        }
        let mut client = Self {
            runtime: Arc::new(runtime),
            service,
            info: PolicyInfo::default(),
            timeout: options.timeout,
        };
        let mut service = client.service.clone();
        client.info = client
            .runtime
            .block_on(service.describe(client.request(DescribeRequest {})))?
            .into_inner();
        Ok(client)
    }

    /// What the server serves, as it answered at connection.
    pub fn info(&self) -> &PolicyInfo {
        &self.info
    }

    /// Starts episode `episode_id`: its noise stream is episode `episode` of a cell seeded
    /// `seed`.
    pub fn reset(&self, episode_id: &str, seed: u64, episode: u64) -> Result<(), Status> {
        let request = ResetRequest {
            episode_id: episode_id.to_string(),
            seed,
            episode,
        };
        let mut service = self.service.clone();
        self.runtime
            .block_on(service.reset(self.request(request)))
            .map(drop)
    }

    /// Records one observation in its episode's history.
    pub fn observe(&self, observation: Observation) -> Result<(), Status> {
        let mut service = self.service.clone();
        self.runtime
            .block_on(service.observe(self.request(observation)))
            .map(drop)
    }

    /// Records one observation and returns the chunk to execute from it.
    pub fn predict_chunk(&self, observation: Observation) -> Result<ActionChunk, Status> {
        let mut service = self.service.clone();
        self.runtime
            .block_on(service.predict_chunk(self.request(observation)))
            .map(tonic::Response::into_inner)
    }

    /// [`predict_chunk`](Self::predict_chunk) for several episodes at once, the calls in
    /// flight together (one connection), so the server can answer them in one batch.
    pub fn predict_chunks(
        &self,
        observations: Vec<Observation>,
    ) -> Vec<Result<ActionChunk, Status>> {
        let calls: Vec<_> = observations
            .into_iter()
            .map(|o| {
                let mut service = self.service.clone();
                let request = self.request(o);
                self.runtime.spawn(async move {
                    service
                        .predict_chunk(request)
                        .await
                        .map(tonic::Response::into_inner)
                })
            })
            .collect();
        self.runtime.block_on(async {
            let mut out = Vec::with_capacity(calls.len());
            for call in calls {
                out.push(
                    call.await
                        .unwrap_or_else(|e| Err(Status::internal(e.to_string()))),
                );
            }
            out
        })
    }

    /// Forgets episode `episode_id` on the server.
    pub fn end_episode(&self, episode_id: &str) -> Result<(), Status> {
        let request = EndRequest {
            episode_id: episode_id.to_string(),
        };
        let mut service = self.service.clone();
        self.runtime
            .block_on(service.end_episode(self.request(request)))
            .map(drop)
    }

    /// Opens a streaming session: requests go out in order as they are sent, chunks come back
    /// as they are ready, both in the background.
    pub fn session(&self) -> Session {
        let (requests, outgoing) = tokio::sync::mpsc::channel::<SessionRequest>(1024);
        let (replies, chunks) = mpsc::channel();
        let mut service = self.service.clone();
        self.runtime.spawn(async move {
            let stream = tokio_stream::wrappers::ReceiverStream::new(outgoing);
            let mut incoming = match service.session(stream).await {
                Ok(response) => response.into_inner(),
                Err(status) => {
                    let _ = replies.send(Err(status));
                    return;
                }
            };
            while let Some(reply) = incoming.next().await {
                let failed = reply.is_err();
                if replies.send(reply).is_err() || failed {
                    return;
                }
            }
        });
        Session {
            requests,
            chunks: Mutex::new(chunks),
            runtime: self.runtime.clone(),
        }
    }

    fn request<T>(&self, message: T) -> Request<T> {
        let mut request = Request::new(message);
        if let Some(timeout) = self.timeout {
            request.set_timeout(timeout);
        }
        request
    }
}

/// A streaming session (see [`Client::session`]); dropping it ends the stream.
pub struct Session {
    requests: tokio::sync::mpsc::Sender<SessionRequest>,
    /// Behind a lock so a session can be shared between threads (one receives at a time).
    chunks: Mutex<mpsc::Receiver<Result<ActionChunk, Status>>>,
    runtime: Arc<Runtime>,
}

impl Session {
    /// Sends one request (a reset, an observation, or an observation that asks for a chunk).
    pub fn send(&self, request: SessionRequest) -> Result<(), Status> {
        let requests = self.requests.clone();
        self.runtime
            .block_on(requests.send(request))
            .map_err(|_| Status::unavailable("the session has ended"))
    }

    /// The next chunk (or the status that ended the stream), waiting up to `timeout`; None if
    /// nothing came in time.
    pub fn recv_timeout(&self, timeout: Duration) -> Option<Result<ActionChunk, Status>> {
        let chunks = self.chunks.lock().unwrap_or_else(|p| p.into_inner());
        match chunks.recv_timeout(timeout) {
            Ok(reply) => Some(reply),
            Err(mpsc::RecvTimeoutError::Timeout) => None,
            Err(mpsc::RecvTimeoutError::Disconnected) => {
                Some(Err(Status::unavailable("the session has ended")))
            }
        }
    }
}

/// An error and its causes on one line (a transport error's message alone says little).
fn source_chain(error: &dyn std::error::Error) -> String {
    let mut line = error.to_string();
    let mut cause = error.source();
    while let Some(e) = cause {
        line.push_str(": ");
        line.push_str(&e.to_string());
        cause = e.source();
    }
    line
}

//! A policy server from Python: the client (`disco.RemotePolicy` and `disco.RobotClient` on
//! [`RemoteCore`] and [`SessionCore`], over `disco_rpc::Client`) and a server run in this
//! process ([`ServerCore`], `disco.serve`), for notebooks and tests.

use std::path::PathBuf;
use std::time::Duration;

use disco::deploy;
use disco::serve::{Batching, ServeSpec, Server};
use disco_rpc::v1::{session_request::Kind, Observation, ResetRequest, SessionRequest};
use disco_rpc::{ActionChunk, Client, ConnectOptions};
use numpy::ndarray::{Array2, Array3};
use numpy::{IntoPyArray, PyArray2, PyArray3, PyReadonlyArray1, PyReadonlyArray2};
use pyo3::create_exception;
use pyo3::prelude::*;

use crate::errors::{bad_value, failed, DiscoError};
use crate::policy::{loading, weight_precision, GuideArgs};

create_exception!(
    _disco,
    RemoteError,
    DiscoError,
    "A policy server refused or failed a call: `code` is the gRPC status name (INVALID_ARGUMENT, UNAUTHENTICATED, RESOURCE_EXHAUSTED, DEADLINE_EXCEEDED, UNAVAILABLE, ...), the message the server's."
);

/// A gRPC status as a [`RemoteError`] with its `code`.
fn remote(status: tonic::Status) -> PyErr {
    let code = format!("{:?}", status.code());
    let name = screaming(&code);
    let err = RemoteError::new_err(format!("{name}: {}", status.message()));
    Python::attach(|py| {
        let _ = err.value(py).setattr("code", name);
    });
    err
}

/// `InvalidArgument` → `INVALID_ARGUMENT`, gRPC's spelling.
fn screaming(camel: &str) -> String {
    let mut out = String::new();
    for (i, c) in camel.chars().enumerate() {
        if c.is_uppercase() && i > 0 {
            out.push('_');
        }
        out.push(c.to_ascii_uppercase());
    }
    out
}

/// A frame split into the server's `observation.state` and `observation.environment_state`.
fn observation(
    id: &str,
    timestep: u64,
    timestamp: f64,
    frame: &[f32],
    state_dim: usize,
) -> Observation {
    Observation {
        episode_id: id.to_string(),
        timestep,
        timestamp,
        state: frame[..state_dim.min(frame.len())].to_vec(),
        environment_state: frame[state_dim.min(frame.len())..].to_vec(),
        images: Vec::new(),
    }
}

/// A connection to a policy server.
#[pyclass(module = "disco._disco")]
pub struct RemoteCore {
    client: Client,
    state_dim: usize,
    obs_dim: usize,
}

#[pymethods]
impl RemoteCore {
    /// Connects to `addr` (`host:port`) with a bearer `token`, TLS trusting the PEM
    /// certificate file `ca_cert` (checked against `domain`), and a deadline of `timeout_s`
    /// seconds on every call.
    #[new]
    #[pyo3(signature = (addr, token = None, ca_cert = None, domain = None, timeout_s = None))]
    fn new(
        py: Python<'_>,
        addr: String,
        token: Option<String>,
        ca_cert: Option<PathBuf>,
        domain: Option<String>,
        timeout_s: Option<f64>,
    ) -> PyResult<Self> {
        let ca_cert = ca_cert
            .map(|p| std::fs::read(&p).map_err(|e| bad_value(format!("{}: {e}", p.display()))))
            .transpose()?;
        let timeout = match timeout_s {
            Some(s) if !(s.is_finite() && s > 0.0) => {
                return Err(bad_value(format!("timeout_s={s}: give seconds > 0")))
            }
            s => s.map(Duration::from_secs_f64),
        };
        let options = ConnectOptions {
            token,
            ca_cert,
            domain,
            timeout,
            max_message_bytes: None,
        };
        let client = py
            .detach(|| Client::connect(&addr, options))
            .map_err(remote)?;
        let features = &client.info().features;
        let state_dim = features.first().map_or(0, |f| f.dim as usize);
        let obs_dim = features.iter().map(|f| f.dim as usize).sum();
        Ok(Self {
            client,
            state_dim,
            obs_dim,
        })
    }

    /// What the server serves: protocol, label, checkpoint_step, guided, features (name,
    /// dim), action_dim, n_obs_steps, n_action_steps, horizon, max_batch.
    fn info(&self, py: Python<'_>) -> PyResult<Py<PyAny>> {
        let i = self.client.info();
        let features: Vec<(String, u32)> =
            i.features.iter().map(|f| (f.name.clone(), f.dim)).collect();
        let dict = pyo3::types::PyDict::new(py);
        dict.set_item("protocol", &i.protocol)?;
        dict.set_item("label", &i.label)?;
        dict.set_item("checkpoint_step", i.checkpoint_step)?;
        dict.set_item("guided", i.guided)?;
        dict.set_item("features", features)?;
        dict.set_item("action_dim", i.action_dim)?;
        dict.set_item("n_obs_steps", i.n_obs_steps)?;
        dict.set_item("n_action_steps", i.n_action_steps)?;
        dict.set_item("horizon", i.horizon)?;
        dict.set_item("max_batch", i.max_batch)?;
        dict.set_item("obs_dim", self.obs_dim)?;
        Ok(dict.into_any().unbind())
    }

    /// Starts episode `ids[i]` with the noise stream of episode `first_episode + i` of the cell
    /// seeded `seed`.
    fn reset(
        &self,
        py: Python<'_>,
        ids: Vec<String>,
        seed: u64,
        first_episode: u64,
    ) -> PyResult<()> {
        py.detach(|| {
            ids.iter()
                .zip(first_episode..)
                .try_for_each(|(id, e)| self.client.reset(id, seed, e))
        })
        .map_err(remote)
    }

    /// Records row `i` of `frames` as episode `ids[i]`'s observation at `timesteps[i]`.
    fn observe(
        &self,
        py: Python<'_>,
        ids: Vec<String>,
        timesteps: Vec<u64>,
        frames: PyReadonlyArray2<'_, f32>,
    ) -> PyResult<()> {
        let rows = self.rows(&ids, &timesteps, &frames)?;
        py.detach(|| rows.into_iter().try_for_each(|o| self.client.observe(o)))
            .map_err(remote)
    }

    /// Records the rows as [`observe`](Self::observe) does and returns each one's chunk,
    /// `rows × n_action_steps × action_dim`; the requests are in flight together, so the
    /// server batches them.
    fn predict<'py>(
        &self,
        py: Python<'py>,
        ids: Vec<String>,
        timesteps: Vec<u64>,
        frames: PyReadonlyArray2<'_, f32>,
    ) -> PyResult<Bound<'py, PyArray3<f32>>> {
        let rows = self.rows(&ids, &timesteps, &frames)?;
        let n = rows.len();
        let chunks = py.detach(|| self.client.predict_chunks(rows));
        let (steps, dim) = (
            self.client.info().n_action_steps as usize,
            self.client.info().action_dim as usize,
        );
        let mut values = Vec::with_capacity(n * steps * dim);
        for chunk in chunks {
            values.extend(chunk.map_err(remote)?.actions);
        }
        let array = Array3::from_shape_vec((n, steps, dim), values).map_err(|e| {
            failed(anyhow::anyhow!(
                "the server's chunk has the wrong size: {e}"
            ))
        })?;
        Ok(array.into_pyarray(py))
    }

    /// Forgets the episodes `ids` on the server.
    fn end(&self, py: Python<'_>, ids: Vec<String>) -> PyResult<()> {
        py.detach(|| ids.iter().try_for_each(|id| self.client.end_episode(id)))
            .map_err(remote)
    }

    /// A streaming session on this connection.
    fn session(&self) -> SessionCore {
        SessionCore {
            session: self.client.session(),
            state_dim: self.state_dim,
            obs_dim: self.obs_dim,
        }
    }
}

impl RemoteCore {
    fn rows(
        &self,
        ids: &[String],
        timesteps: &[u64],
        frames: &PyReadonlyArray2<'_, f32>,
    ) -> PyResult<Vec<Observation>> {
        let frames = frames.as_array();
        if frames.nrows() != ids.len() || timesteps.len() != ids.len() {
            return Err(bad_value(format!(
                "{} episode ids, {} timesteps and {} frames: give one of each per row",
                ids.len(),
                timesteps.len(),
                frames.nrows()
            )));
        }
        Ok(frames
            .rows()
            .into_iter()
            .zip(ids.iter().zip(timesteps))
            .map(|(row, (id, &t))| {
                let frame: Vec<f32> = row.iter().copied().collect();
                observation(id, t, 0.0, &frame, self.state_dim)
            })
            .collect())
    }
}

/// A streaming session: requests go out in order, chunks come back as they are drawn.
#[pyclass(module = "disco._disco")]
pub struct SessionCore {
    session: disco_rpc::Session,
    state_dim: usize,
    obs_dim: usize,
}

#[pymethods]
impl SessionCore {
    fn reset(&self, py: Python<'_>, id: String, seed: u64, episode: u64) -> PyResult<()> {
        let kind = Kind::Reset(ResetRequest {
            episode_id: id,
            seed,
            episode,
        });
        py.detach(|| self.session.send(SessionRequest { kind: Some(kind) }))
            .map_err(remote)
    }

    /// Sends episode `id`'s observation at `timestep`; with `predict`, asks for its chunk.
    #[pyo3(signature = (id, timestep, frame, timestamp, predict))]
    fn send(
        &self,
        py: Python<'_>,
        id: String,
        timestep: u64,
        frame: PyReadonlyArray1<'_, f32>,
        timestamp: f64,
        predict: bool,
    ) -> PyResult<()> {
        let frame = frame.as_slice()?;
        if frame.len() != self.obs_dim {
            return Err(bad_value(format!(
                "observation has {} values; the served policy observes {}",
                frame.len(),
                self.obs_dim
            )));
        }
        let obs = observation(&id, timestep, timestamp, frame, self.state_dim);
        let kind = if predict {
            Kind::Predict(obs)
        } else {
            Kind::Observe(obs)
        };
        py.detach(|| self.session.send(SessionRequest { kind: Some(kind) }))
            .map_err(remote)
    }

    /// The next chunk, waiting up to `timeout_s`: (episode id, first timestep, actions
    /// `n × action_dim`, server latency in µs, batch size), or None if none came in time.
    #[allow(clippy::type_complexity)]
    fn recv<'py>(
        &self,
        py: Python<'py>,
        timeout_s: f64,
    ) -> PyResult<Option<(String, u64, Bound<'py, PyArray2<f32>>, u64, u32)>> {
        let wait = Duration::from_secs_f64(timeout_s.max(0.0));
        let Some(reply) = py.detach(|| self.session.recv_timeout(wait)) else {
            return Ok(None);
        };
        let ActionChunk {
            episode_id,
            timestep,
            action_dim,
            actions,
            server_latency_us,
            batch_size,
            ..
        } = reply.map_err(remote)?;
        let dim = action_dim.max(1) as usize;
        let array = Array2::from_shape_vec((actions.len() / dim, dim), actions).map_err(|e| {
            failed(anyhow::anyhow!(
                "the server's chunk has the wrong size: {e}"
            ))
        })?;
        Ok(Some((
            episode_id,
            timestep,
            array.into_pyarray(py),
            server_latency_us,
            batch_size,
        )))
    }
}

/// A policy server running in this process, on a thread of its own, until stopped.
#[pyclass(module = "disco._disco")]
pub struct ServerCore {
    address: String,
    label: String,
    stop: Option<tokio::sync::oneshot::Sender<()>>,
    thread: Option<std::thread::JoinHandle<anyhow::Result<()>>>,
}

#[pymethods]
impl ServerCore {
    /// Loads the policy at `path` as `disco.Policy.load` does (steered when `guide` is
    /// given) and serves it on `addr` (port 0: any free port).
    #[new]
    #[pyo3(signature = (path, task = None, guide = None, executed_steps = None, device = "cpu", playtable = true, proprio_dim = None, addr = "127.0.0.1:0", batch_window_ms = 2.0, max_batch = 64, queue = 256, token_file = None, weights = "f32"))]
    #[allow(clippy::too_many_arguments)]
    fn new(
        py: Python<'_>,
        path: PathBuf,
        task: Option<String>,
        guide: Option<GuideArgs>,
        executed_steps: Option<usize>,
        device: &str,
        playtable: bool,
        proprio_dim: Option<usize>,
        addr: &str,
        batch_window_ms: f64,
        max_batch: usize,
        queue: usize,
        token_file: Option<PathBuf>,
        weights: &str,
    ) -> PyResult<Self> {
        let weights = weight_precision(weights)?;
        let (target, steering, device) = loading(
            task.as_deref(),
            guide.as_ref(),
            playtable,
            proprio_dim,
            device,
        )?;
        if !(batch_window_ms.is_finite() && (0.0..=1000.0).contains(&batch_window_ms)) {
            return Err(bad_value(format!(
                "batch_window_ms={batch_window_ms}: between 0 and 1000"
            )));
        }
        let spec = ServeSpec {
            addr: addr
                .parse()
                .map_err(|e| bad_value(format!("addr={addr:?}: {e}")))?,
            batching: Batching {
                window: Duration::from_secs_f64(batch_window_ms / 1e3),
                max_batch,
                queue,
            },
            token_file,
            ..ServeSpec::default()
        };
        spec.check().map_err(|e| bad_value(e.to_string()))?;
        let (bound, bound_rx) = std::sync::mpsc::channel();
        let (stop, stopped) = tokio::sync::oneshot::channel::<()>();
        let thread = std::thread::spawn(move || -> anyhow::Result<()> {
            let started = (|| {
                let device = device.device()?;
                let loaded =
                    deploy::load(&path, &target, &steering, executed_steps, weights, &device)?;
                let runtime = tokio::runtime::Runtime::new()?;
                let server = runtime.block_on(Server::bind(loaded, &spec))?;
                anyhow::Ok((runtime, server))
            })();
            let (runtime, server) = match started {
                Ok(s) => s,
                Err(e) => {
                    let _ = bound.send(Err(e));
                    return Ok(());
                }
            };
            let _ = bound.send(Ok((server.local_addr(), server.info().label.clone())));
            runtime.block_on(server.run(async {
                let _ = stopped.await;
            }))
        });
        let (address, label) = py
            .detach(move || bound_rx.recv())
            .map_err(|_| failed(anyhow::anyhow!("the server thread stopped before binding")))?
            .map_err(failed)?;
        Ok(Self {
            address: address.to_string(),
            label,
            stop: Some(stop),
            thread: Some(thread),
        })
    }

    /// `host:port` it listens on.
    #[getter]
    fn address(&self) -> &str {
        &self.address
    }

    #[getter]
    fn label(&self) -> &str {
        &self.label
    }

    /// Stops accepting, answers the calls in flight, and waits for the server to end.
    fn stop(&mut self, py: Python<'_>) -> PyResult<()> {
        if let Some(stop) = self.stop.take() {
            let _ = stop.send(());
        }
        if let Some(thread) = self.thread.take() {
            py.detach(|| thread.join())
                .map_err(|_| failed(anyhow::anyhow!("the server thread panicked")))?
                .map_err(failed)?;
        }
        Ok(())
    }
}

impl Drop for ServerCore {
    fn drop(&mut self) {
        if let Some(stop) = self.stop.take() {
            let _ = stop.send(());
        }
    }
}

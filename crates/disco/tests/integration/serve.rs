//! `disco serve`: a server on a free loopback port answering concurrent clients, refusing
//! each malformed input by name, surviving a panicking batch and a client killed mid-stream,
//! checking its token, bounding its queue, honouring deadlines; the binary drains on SIGTERM
//! and exits 0.

use std::io::{BufRead, BufReader, Read, Write};
use std::net::SocketAddr;
use std::path::PathBuf;
use std::process::{Command, Stdio};
use std::time::Duration;

use disco::deploy::{Loaded, Meta};
use disco::env::ObsFeature;
use disco::eval::PolicyKey;
use disco::rollout::{episode_rngs, ActionSelector, ObsBatch, Policy, PolicyIo};
use disco::serve::{Batching, ServeSpec, Server};
use disco_data::{Dataset, OBS_ENV_STATE, OBS_STATE};
use disco_rpc::v1::{image, session_request, Image, Observation, RawImage, SessionRequest};
use disco_rpc::{Client, ConnectOptions};
use rand::Rng;
use rand_chacha::ChaCha8Rng;
use tonic::Code;

const FEATURES: &[ObsFeature] = &[
    ObsFeature {
        name: OBS_STATE,
        dim: 2,
    },
    ObsFeature {
        name: OBS_ENV_STATE,
        dim: 1,
    },
];

/// A policy of 2 frames of 3 values, 3 actions of 2 per chunk: each action is the oldest
/// state plus the newest times its step, plus one noise draw per chunk from the row's stream;
/// it panics when the newest state starts with 13, and takes `delay` per call.
struct Fake {
    delay: Duration,
}

impl Policy for Fake {
    fn io(&self) -> PolicyIo {
        PolicyIo::state(2, 3)
    }

    fn predict_action_chunk(
        &mut self,
        obs: &ObsBatch<'_>,
        rngs: &mut [&mut ChaCha8Rng],
        out: &mut Vec<f32>,
    ) -> anyhow::Result<()> {
        std::thread::sleep(self.delay);
        for (h, rng) in obs.histories().zip(rngs.iter_mut()) {
            assert!(h[3] != 13.0, "thirteen");
            let noise: f32 = rng.random();
            for step in 0..3 {
                for d in 0..2 {
                    out.push(h[d] + h[3 + d] * step as f32 + noise);
                }
            }
        }
        Ok(())
    }
}

fn loaded(delay: Duration) -> Loaded {
    Loaded {
        policy: Box::new(Fake { delay }),
        meta: Meta {
            label: "fake".into(),
            key: PolicyKey {
                sidecar: PathBuf::from("fake"),
                digest: None,
            },
            step: 0,
            horizon: 4,
            obs_dim: 3,
            action_dim: 2,
            features: FEATURES,
            observed: FEATURES.to_vec(),
            camera_names: &[],
        },
    }
}

/// A server on a free loopback port, stopped when dropped.
struct Running {
    addr: SocketAddr,
    stop: Option<tokio::sync::oneshot::Sender<()>>,
    thread: Option<std::thread::JoinHandle<()>>,
}

impl Drop for Running {
    fn drop(&mut self) {
        let _ = self.stop.take().unwrap().send(());
        self.thread.take().unwrap().join().unwrap();
    }
}

fn start(delay: Duration, spec: ServeSpec) -> Running {
    start_serving(loaded(delay), spec)
}

fn start_serving(policy: Loaded, spec: ServeSpec) -> Running {
    let (tx, rx) = std::sync::mpsc::channel();
    let (stop, stopped) = tokio::sync::oneshot::channel::<()>();
    let thread = std::thread::spawn(move || {
        let runtime = tokio::runtime::Runtime::new().unwrap();
        runtime.block_on(async move {
            let spec = ServeSpec {
                addr: "127.0.0.1:0".parse().unwrap(),
                ..spec
            };
            let server = Server::bind(policy, &spec).await.unwrap();
            tx.send(server.local_addr()).unwrap();
            server
                .run(async {
                    let _ = stopped.await;
                })
                .await
                .unwrap();
        });
    });
    Running {
        addr: rx.recv().unwrap(),
        stop: Some(stop),
        thread: Some(thread),
    }
}

fn connect(addr: SocketAddr) -> Client {
    Client::connect(&addr.to_string(), ConnectOptions::default()).unwrap()
}

fn obs(id: &str, t: u64, state: [f32; 2], env: f32) -> Observation {
    Observation {
        episode_id: id.into(),
        timestep: t,
        timestamp: t as f64 / 30.0,
        state: state.to_vec(),
        environment_state: vec![env],
        images: vec![],
    }
}

/// The observation of episode `e` at step `t`.
fn frame(e: u64, t: u64) -> ([f32; 2], f32) {
    ([e as f32 + 0.5, t as f32 * 0.25], -(t as f32))
}

#[test]
fn concurrent_clients_get_the_chunks_a_local_selector_gives_and_are_batched() {
    let server = start(Duration::from_millis(5), ServeSpec::default());
    let info = connect(server.addr).info().clone();
    assert_eq!(
        (info.n_obs_steps, info.n_action_steps, info.action_dim),
        (2, 3, 2)
    );
    assert_eq!(info.protocol, "disco.serve.v1");
    let clients: Vec<_> = (0..8u64)
        .map(|e| {
            let addr = server.addr;
            std::thread::spawn(move || {
                let client = connect(addr);
                let id = format!("episode-{e}");
                client.reset(&id, 7, e).unwrap();
                let (mut actions, mut batches) = (Vec::new(), Vec::new());
                for t in 0..9 {
                    let (s, env) = frame(e, t);
                    if t % 3 == 0 {
                        let chunk = client.predict_chunk(obs(&id, t, s, env)).unwrap();
                        assert_eq!((chunk.timestep, chunk.action_dim), (t, 2));
                        batches.push(chunk.batch_size);
                        actions.extend(chunk.actions);
                    } else {
                        client.observe(obs(&id, t, s, env)).unwrap();
                    }
                }
                (actions, batches)
            })
        })
        .collect();
    let mut batched = 0;
    for (e, client) in clients.into_iter().enumerate() {
        let (remote, batches) = client.join().unwrap();
        batched += batches.iter().filter(|&&b| b > 1).count();
        let mut local = ActionSelector::new(
            Fake {
                delay: Duration::ZERO,
            },
            3,
            2,
        )
        .unwrap();
        local.reset(vec![episode_rngs(7, e as u64).1], e as u64);
        let mut expected = Vec::new();
        for t in 0..9 {
            let (s, env) = frame(e as u64, t);
            local
                .select_action(&[s[0], s[1], env], &mut expected)
                .unwrap();
        }
        assert_eq!(remote, expected, "episode {e}");
    }
    assert!(
        batched > 0,
        "8 concurrent clients never shared a policy call"
    );
}

#[test]
fn malformed_input_is_refused_by_field_and_the_server_goes_on() {
    let server = start(Duration::ZERO, ServeSpec::default());
    let client = connect(server.addr);
    client.reset("e", 0, 0).unwrap();
    let good = obs("e", 0, [1.0, 2.0], 3.0);
    let mut cases: Vec<(Observation, &str)> = Vec::new();
    let mut short = good.clone();
    short.state.pop();
    cases.push((short, "state has 1 values; the policy observes 2"));
    let mut nan = good.clone();
    nan.environment_state[0] = f32::NAN;
    cases.push((nan, "environment_state[0] is NaN"));
    let mut inf = good.clone();
    inf.state[1] = f32::INFINITY;
    cases.push((inf, "state[1] is inf"));
    let raw = |side: u32| RawImage {
        rgb: vec![0; (side * side * 3) as usize],
        height: side,
        width: side,
    };
    let mut camera = good.clone();
    camera.images.push(Image {
        camera: "wrist".into(),
        data: Some(image::Data::Raw(raw(8))),
    });
    cases.push((
        camera,
        "images[0].camera \"wrist\" is not a camera the policy observes",
    ));
    let mut huge = good.clone();
    huge.images.push(Image {
        camera: "static".into(),
        data: Some(image::Data::Raw(raw(1100))),
    });
    cases.push((huge, "images[0].raw is 1100×1100; at most 1024×1024"));
    let mut stranger = good.clone();
    stranger.episode_id = "never".into();
    cases.push((stranger, "episode_id \"never\" was never reset"));
    for (bad, says) in cases {
        for status in [
            client.predict_chunk(bad.clone()).unwrap_err(),
            client.observe(bad.clone()).unwrap_err(),
        ] {
            assert_eq!(status.code(), Code::InvalidArgument, "{says}: {status:?}");
            assert!(
                status.message().contains(says),
                "{says}: {}",
                status.message()
            );
        }
    }
    // A refused observation left no trace: the episode goes on from timestep 0.
    assert_eq!(client.predict_chunk(good).unwrap().actions.len(), 6);
    let back = client.observe(obs("e", 0, [1.0, 2.0], 3.0)).unwrap_err();
    assert!(
        back.message().contains("timestep 0 is not after"),
        "{back:?}"
    );
}

#[test]
fn a_panicking_batch_fails_alone_and_a_killed_client_harms_no_one() {
    let server = start(Duration::ZERO, ServeSpec::default());
    let client = connect(server.addr);
    client.reset("p", 0, 0).unwrap();
    let panic = client
        .predict_chunk(obs("p", 0, [13.0, 0.0], 0.0))
        .unwrap_err();
    assert_eq!(panic.code(), Code::Internal);
    assert!(panic.message().contains("panicked"), "{panic:?}");
    // The episode's noise stream came back: it asks again.
    assert!(client.predict_chunk(obs("p", 1, [1.0, 0.0], 0.0)).is_ok());

    // A client streaming with a chunk in flight, killed: its runtime and connection vanish.
    let doomed = connect(server.addr);
    let session = doomed.session();
    let reset = session_request::Kind::Reset(disco_rpc::ResetRequest {
        episode_id: "doomed".into(),
        seed: 0,
        episode: 0,
    });
    session.send(SessionRequest { kind: Some(reset) }).unwrap();
    let predict = session_request::Kind::Predict(obs("doomed", 0, [1.0, 1.0], 1.0));
    session
        .send(SessionRequest {
            kind: Some(predict),
        })
        .unwrap();
    let chunk = session
        .recv_timeout(Duration::from_secs(10))
        .unwrap()
        .unwrap();
    assert_eq!(
        (chunk.episode_id.as_str(), chunk.actions.len()),
        ("doomed", 6)
    );
    let observe = session_request::Kind::Observe(obs("doomed", 1, [1.0, 1.0], 1.0));
    session
        .send(SessionRequest {
            kind: Some(observe),
        })
        .unwrap();
    let predict = session_request::Kind::Predict(obs("doomed", 2, [1.0, 1.0], 1.0));
    session
        .send(SessionRequest {
            kind: Some(predict),
        })
        .unwrap();
    drop(session);
    drop(doomed);
    assert!(client.predict_chunk(obs("p", 2, [2.0, 0.0], 0.0)).is_ok());
    let fresh = connect(server.addr);
    fresh.reset("after", 0, 0).unwrap();
    assert!(fresh
        .predict_chunk(obs("after", 0, [0.0, 0.0], 0.0))
        .is_ok());
}

#[test]
fn a_full_queue_refuses_and_a_passed_deadline_is_exceeded() {
    let spec = ServeSpec {
        batching: Batching {
            window: Duration::ZERO,
            max_batch: 1,
            queue: 1,
        },
        ..ServeSpec::default()
    };
    let server = start(Duration::from_millis(300), spec);
    let calls: Vec<_> = (0..4)
        .map(|e| {
            let addr = server.addr;
            std::thread::spawn(move || {
                let client = connect(addr);
                let id = format!("q{e}");
                client.reset(&id, 0, e).unwrap();
                let first = client.predict_chunk(obs(&id, 0, [0.0, 0.0], 0.0)).map(drop);
                if first.is_err() {
                    // A refused observation is sent again, at the same timestep, until the
                    // queue takes it (on a loaded machine the first wave may still be
                    // drawing when the retries come).
                    let mut again = first.clone();
                    for _ in 0..40 {
                        std::thread::sleep(Duration::from_millis(300));
                        again = client.predict_chunk(obs(&id, 0, [0.0, 0.0], 0.0)).map(drop);
                        if !again
                            .as_ref()
                            .is_err_and(|s| s.code() == Code::ResourceExhausted)
                        {
                            break;
                        }
                    }
                    again.unwrap();
                }
                first
            })
        })
        .collect();
    let codes: Vec<Code> = calls
        .into_iter()
        .map(|c| c.join().unwrap().err().map_or(Code::Ok, |s| s.code()))
        .collect();
    assert!(codes.contains(&Code::ResourceExhausted), "{codes:?}");
    assert!(codes.contains(&Code::Ok), "{codes:?}");

    let hurried = Client::connect(
        &server.addr.to_string(),
        ConnectOptions {
            timeout: Some(Duration::from_millis(50)),
            ..ConnectOptions::default()
        },
    )
    .unwrap();
    hurried.reset("late", 0, 0).unwrap();
    let late = hurried
        .predict_chunk(obs("late", 0, [0.0, 0.0], 0.0))
        .unwrap_err();
    // The server answers DEADLINE_EXCEEDED ahead of tonic's own timer on the header, which
    // says CANCELLED "Timeout expired" when the handler started late (a loaded machine).
    let expired = match late.code() {
        Code::DeadlineExceeded => late.message().contains("deadline"),
        Code::Cancelled => late.message().contains("Timeout expired"),
        _ => false,
    };
    assert!(expired, "{late:?}");
}

/// One HTTP/1.1 GET of `path`: (status line, body).
fn http_get(addr: SocketAddr, path: &str, token: Option<&str>) -> (String, String) {
    let mut stream = std::net::TcpStream::connect(addr).unwrap();
    let auth = token.map_or(String::new(), |t| format!("authorization: Bearer {t}\r\n"));
    write!(
        stream,
        "GET {path} HTTP/1.1\r\nhost: x\r\n{auth}connection: close\r\n\r\n"
    )
    .unwrap();
    let mut reply = String::new();
    stream.read_to_string(&mut reply).unwrap();
    let status = reply.lines().next().unwrap_or_default().to_string();
    (status, reply)
}

#[test]
fn the_token_guards_calls_and_metrics_and_health_answers() {
    let dir = tempfile::tempdir().unwrap();
    let token = dir.path().join("token");
    std::fs::write(&token, "let-me-in\n").unwrap();
    let spec = ServeSpec {
        token_file: Some(token),
        ..ServeSpec::default()
    };
    let server = start(Duration::ZERO, spec);
    let addr = server.addr.to_string();
    for wrong in [None, Some("let-me-out".to_string())] {
        let options = ConnectOptions {
            token: wrong,
            ..ConnectOptions::default()
        };
        let status = Client::connect(&addr, options).err().unwrap();
        assert_eq!(status.code(), Code::Unauthenticated, "{status:?}");
    }
    let options = ConnectOptions {
        token: Some("let-me-in".into()),
        ..ConnectOptions::default()
    };
    let client = Client::connect(&addr, options).unwrap();
    client.reset("t", 0, 0).unwrap();
    client.predict_chunk(obs("t", 0, [0.0, 0.0], 0.0)).unwrap();

    let (status, _) = http_get(server.addr, "/metrics", None);
    assert!(status.contains("401"), "{status}");
    let (status, text) = http_get(server.addr, "/metrics", Some("let-me-in"));
    assert!(status.contains("200"), "{status}");
    assert!(
        text.contains(r#"disco_serve_calls_total{method="PredictChunk",code="Ok"} 1"#),
        "{text}"
    );
    assert!(text.contains("disco_serve_batch_rows_count 1"), "{text}");

    let runtime = tokio::runtime::Runtime::new().unwrap();
    let serving = runtime.block_on(async {
        use tonic_health::pb::{health_client::HealthClient, HealthCheckRequest};
        let channel = tonic::transport::Endpoint::from_shared(format!("http://{addr}"))
            .unwrap()
            .connect()
            .await
            .unwrap();
        let mut health = HealthClient::new(channel);
        let request = HealthCheckRequest {
            service: "disco.serve.v1.PolicyService".into(),
        };
        health.check(request).await.unwrap().into_inner().status
    });
    assert_eq!(serving, 1, "SERVING");
}

#[test]
fn the_binary_drains_in_flight_calls_on_sigterm_and_exits_0() {
    let tmp = tempfile::tempdir().unwrap();
    let play = crate::tiny::write_two_episode_play(&tmp.path().join("play"), &[]);
    let run = crate::tiny::train_policy(&Dataset::open(&play).unwrap(), &tmp.path().join("run"));
    // A long batching window keeps the chunk in flight while SIGTERM arrives.
    let mut child = Command::new(env!("CARGO_BIN_EXE_disco"))
        .args(["serve", "--policy"])
        .arg(&run)
        .args([
            "--task",
            "drawer_open",
            "--addr",
            "127.0.0.1:0",
            "--batch-window-ms",
            "600",
        ])
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let mut stdout = BufReader::new(child.stdout.take().unwrap());
    let mut line = String::new();
    stdout.read_line(&mut line).unwrap();
    let addr = line.rsplit("http://").next().unwrap().trim().to_string();
    assert!(line.starts_with("disco serve: run"), "{line}");
    let client = Client::connect(&addr, ConnectOptions::default()).unwrap();
    assert_eq!(client.info().features.len(), 2);
    client.reset("drain", 0, 0).unwrap();
    let dims: Vec<usize> = client
        .info()
        .features
        .iter()
        .map(|f| f.dim as usize)
        .collect();
    let in_flight = std::thread::spawn(move || {
        let observation = Observation {
            episode_id: "drain".into(),
            state: vec![0.1; dims[0]],
            environment_state: vec![0.0; dims[1]],
            ..Observation::default()
        };
        client.predict_chunk(observation)
    });
    std::thread::sleep(Duration::from_millis(200));
    let killed = Command::new("kill")
        .args(["-TERM", &child.id().to_string()])
        .status()
        .unwrap();
    assert!(killed.success());
    let chunk = in_flight.join().unwrap().unwrap();
    assert_eq!(chunk.actions.len() % 7, 0);
    let status = child.wait().unwrap();
    let (mut rest, mut stderr) = (String::new(), String::new());
    stdout.read_to_string(&mut rest).unwrap();
    child
        .stderr
        .take()
        .unwrap()
        .read_to_string(&mut stderr)
        .unwrap();
    assert!(status.success(), "{status:?}: {stderr}");
    assert!(rest.contains("shutting down"), "{rest}");
}

#[test]
fn tls_serves_a_client_that_trusts_the_certificate_and_refuses_plain_text() {
    let dir = tempfile::tempdir().unwrap();
    let (cert, key) = (dir.path().join("cert.pem"), dir.path().join("key.pem"));
    let made = Command::new("openssl")
        .args([
            "req",
            "-x509",
            "-newkey",
            "ec",
            "-pkeyopt",
            "ec_paramgen_curve:prime256v1",
        ])
        .args(["-nodes", "-days", "1", "-subj", "/CN=localhost"])
        .args(["-addext", "subjectAltName=DNS:localhost"])
        .args(["-addext", "basicConstraints=critical,CA:FALSE", "-keyout"])
        .arg(&key)
        .arg("-out")
        .arg(&cert)
        .stderr(Stdio::null())
        .status()
        .expect("openssl makes a test certificate");
    assert!(made.success());
    let spec = ServeSpec {
        tls: Some(disco::serve::TlsFiles {
            cert: cert.clone(),
            key,
        }),
        ..ServeSpec::default()
    };
    let server = start(Duration::ZERO, spec);
    let options = ConnectOptions {
        ca_cert: Some(std::fs::read(&cert).unwrap()),
        domain: Some("localhost".into()),
        ..ConnectOptions::default()
    };
    let client = Client::connect(&server.addr.to_string(), options).unwrap();
    client.reset("tls", 0, 0).unwrap();
    assert_eq!(
        client
            .predict_chunk(obs("tls", 0, [0.0, 0.0], 0.0))
            .unwrap()
            .actions
            .len(),
        6
    );
    assert!(Client::connect(&server.addr.to_string(), ConnectOptions::default()).is_err());
}

/// A frame of `side`² RGB pixels, a pattern of `seed`.
fn pattern(side: usize, seed: usize) -> Vec<u8> {
    (0..side * side * 3)
        .map(|i| ((i * 13 + seed * 71) % 256) as u8)
        .collect()
}

fn camera_image(camera: &str, side: usize, rgb: &[u8], png: bool) -> Image {
    let data = if png {
        let img = disco_io::RgbImage {
            width: side,
            height: side,
            rgb: rgb.to_vec(),
        };
        image::Data::Png(img.to_png(Default::default()).unwrap())
    } else {
        image::Data::Raw(RawImage {
            rgb: rgb.to_vec(),
            height: side as u32,
            width: side as u32,
        })
    };
    Image {
        camera: camera.into(),
        data: Some(data),
    }
}

#[test]
fn an_image_policy_is_served_from_raw_png_or_jpeg_frames_as_it_acts_locally() {
    use disco::deploy::Target;
    use disco::guidance::Steering;
    use disco::modality::ModalityChoice;
    use disco::policy::stage::{run_train_policy, ScheduleOverrides, TrainPolicySpec};
    use disco::rollout::ImageHistories;
    use disco_nn::{cpu_device, ComputeDevice, WeightPrecision};

    const SIDE: usize = 40;
    let tmp = tempfile::tempdir().unwrap();
    let play = crate::tiny::write_two_episode_play(
        &tmp.path().join("play"),
        &crate::tiny::both_cameras(SIDE),
    );
    let run = tmp.path().join("run");
    run_train_policy(TrainPolicySpec {
        device: ComputeDevice::Cpu,
        data: play,
        out: run.clone(),
        preset: disco::policy::Preset::Cpu,
        down_dims: vec![16, 32],
        n_obs_steps: 2,
        observe: disco::policy::stage::Observation {
            modality: ModalityChoice::Image,
            cameras: vec!["static".into(), "gripper".into()],
        },
        resume: false,
        schedule: ScheduleOverrides {
            steps: Some(2),
            batch_size: Some(2),
            seed: Some(4),
            ..Default::default()
        },
    })
    .unwrap();
    let load = || {
        let target = Target::Playtable(Some(disco_sim::Task::DrawerOpen));
        disco::deploy::load(
            &run,
            &target,
            &Steering::None,
            None,
            WeightPrecision::F32,
            &cpu_device(),
        )
        .unwrap()
    };
    let server = start_serving(load(), ServeSpec::default());
    let client = connect(server.addr);
    let info = client.info().clone();
    let cameras: Vec<(&str, u32)> = info
        .cameras
        .iter()
        .map(|c| (c.name.as_str(), c.height))
        .collect();
    assert_eq!(cameras, [("static", 40), ("gripper", 40)]);
    let features: Vec<(&str, u32)> = info
        .features
        .iter()
        .map(|f| (f.name.as_str(), f.dim))
        .collect();
    assert_eq!(
        features,
        [("observation.state", 8)],
        "an image policy reads the proprio state alone"
    );

    // Two steps of one episode: states and camera frames, sent raw or as PNG.
    let states: Vec<Vec<f32>> = (0..2)
        .map(|t| (0..8).map(|k| (k + t) as f32 * 0.1).collect())
        .collect();
    let frames: Vec<[Vec<u8>; 2]> = (0..2)
        .map(|t| [pattern(SIDE, t), pattern(SIDE, t + 5)])
        .collect();
    let step = |id: &str, t: usize, png: bool| Observation {
        episode_id: id.into(),
        timestep: t as u64,
        state: states[t].clone(),
        images: vec![
            camera_image("static", SIDE, &frames[t][0], png),
            camera_image("gripper", SIDE, &frames[t][1], png),
        ],
        ..Observation::default()
    };
    let mut chunks = Vec::new();
    for (id, png) in [("raw", false), ("png", true)] {
        client.reset(id, 3, 0).unwrap();
        client.observe(step(id, 0, png)).unwrap();
        chunks.push(client.predict_chunk(step(id, 1, png)).unwrap().actions);
    }
    assert_eq!(chunks[0], chunks[1], "a PNG frame is its raw frame");

    // The same histories through the loaded policy directly.
    let mut local = load();
    let io = local.policy.io();
    let mut history = Vec::new();
    for state in &states {
        history.extend_from_slice(state);
        history.extend(std::iter::repeat_n(0.0, 24));
    }
    let rgb: Vec<Vec<u8>> = (0..2)
        .map(|c| [frames[0][c].clone(), frames[1][c].clone()].concat())
        .collect();
    let obs = ObsBatch {
        images: ImageHistories {
            cameras: &io.cameras,
            rgb: &rgb,
            renders: 2,
        },
        ..ObsBatch::state(&history, 2, 32, &[0])
    };
    let mut rng = episode_rngs(3, 0).1;
    let mut expected = Vec::new();
    local
        .policy
        .predict_action_chunk(&obs, &mut [&mut rng], &mut expected)
        .unwrap();
    assert_eq!(
        chunks[0], expected,
        "the server's chunk is the local policy's, bit for bit"
    );

    // Refusals name the image.
    client.reset("bad", 0, 0).unwrap();
    let mut missing = step("bad", 0, false);
    missing.images.pop();
    let small = Observation {
        images: vec![
            camera_image("static", 20, &pattern(20, 0), true),
            camera_image("gripper", SIDE, &frames[0][1], false),
        ],
        ..step("bad", 0, false)
    };
    for (bad, says) in [
        (missing, "images has no frame of camera \"gripper\""),
        (
            small,
            "images[0] is 20×20; the policy observes static at 40×40",
        ),
    ] {
        let status = client.observe(bad).unwrap_err();
        assert_eq!(status.code(), Code::InvalidArgument);
        assert!(
            status.message().contains(says),
            "{says}: {}",
            status.message()
        );
    }
    // A JPEG frame (a 40 px fixture) decodes and is served.
    let jpeg = std::fs::read(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/tests/fixtures/frame40.jpg"
    ))
    .unwrap();
    let with_jpeg = Observation {
        images: vec![
            Image {
                camera: "static".into(),
                data: Some(image::Data::Jpeg(jpeg)),
            },
            camera_image("gripper", SIDE, &frames[0][1], false),
        ],
        ..step("bad", 0, false)
    };
    let chunk = client.predict_chunk(with_jpeg).unwrap();
    assert!(chunk.actions.iter().all(|a| a.is_finite()) && !chunk.actions.is_empty());
}

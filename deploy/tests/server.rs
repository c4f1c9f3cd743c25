//! The NavDP-compatible server over real TCP, with the shipped checkpoint: replies of the
//! right shapes that match the evaluator's planning decision on the same observation, every
//! class of malformed request refused with a 4xx JSON error while the server keeps serving,
//! concurrent clients, RTC state across calls, and the metrics.

use std::net::SocketAddr;
use std::path::PathBuf;
use std::sync::Arc;

use candle_core::{Device, Tensor};
use serde_json::{Value, json};
use xnavdp_deploy::plan::plan;
use xnavdp_deploy::server::client::{Frame, NavdpClient, Reply, step_parts};
use xnavdp_deploy::server::{Server, ServerConfig, serve};
use xnavdp_env::embodiment::Embodiment;
use xnavdp_env::vec_env::{EnvConfig, VecEnv};
use xnavdp_policy::load::load_policy;
use xnavdp_policy::model::Policy;
use xnavdp_scenes::RobotId;
use xnavdp_scenes::camera::{DEFAULT_MIN_DEPTH, remap_depth};
use xnavdp_scenes::split::{self, Split};
use xnavdp_scenes::virtual_camera::{VirtualCamera, VirtualMount};

fn checkpoint() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../checkpoints/navdp-tiny.safetensors")
}

/// A server on a free loopback port, stopped when the guard drops.
struct Running {
    addr: SocketAddr,
    stop: Option<tokio::sync::oneshot::Sender<()>>,
    thread: Option<std::thread::JoinHandle<()>>,
}

impl Drop for Running {
    fn drop(&mut self) {
        if let Some(stop) = self.stop.take() {
            let _ = stop.send(());
        }
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

fn start(config: ServerConfig) -> Running {
    let server = Arc::new(Server::new(load_policy(&checkpoint()).unwrap(), config).unwrap());
    let (addr_tx, addr_rx) = std::sync::mpsc::channel();
    let (stop, stopped) = tokio::sync::oneshot::channel::<()>();
    let thread = std::thread::spawn(move || {
        let rt = tokio::runtime::Builder::new_multi_thread()
            .worker_threads(2)
            .enable_all()
            .build()
            .unwrap();
        rt.block_on(async move {
            let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
            addr_tx.send(listener.local_addr().unwrap()).unwrap();
            serve(listener, server, async {
                let _ = stopped.await;
            })
            .await
            .unwrap();
        });
    });
    Running {
        addr: addr_rx.recv().unwrap(),
        stop: Some(stop),
        thread: Some(thread),
    }
}

fn quiet() -> ServerConfig {
    ServerConfig {
        log_requests: false,
        ..ServerConfig::default()
    }
}

/// Two images as Dingo's own camera takes them (first test scene), as frames: what a
/// robot sends.
fn observations() -> (Vec<Frame>, Vec<[f64; 2]>) {
    let spec = split::entries(Split::Test)[0].generate();
    let config = EnvConfig {
        envs: 2,
        render_depth: true,
        seed: 3,
        ..EnvConfig::default()
    };
    let camera = Embodiment::builtin(RobotId::Dingo).seen_through(&["dingo=off".parse().unwrap()]);
    let env = VecEnv::new(spec, config, &[camera]).unwrap();
    let frames = env
        .observations()
        .iter()
        .map(|o| Frame {
            width: o.width as usize,
            height: o.height as usize,
            bgr: o.depth.iter().flat_map(|d| [(d * 50.0) as u8; 3]).collect(),
            depth_m: o.depth.clone(),
        })
        .collect();
    let goals = env
        .observations()
        .iter()
        .map(|o| [f64::from(o.goal[0]), f64::from(o.goal[1])])
        .collect();
    (frames, goals)
}

/// A grey frame of constant depth.
fn flat(width: usize, height: usize, depth: f32) -> Frame {
    Frame {
        width,
        height,
        bgr: vec![128; width * height * 3],
        depth_m: vec![depth; width * height],
    }
}

fn policy_intrinsic() -> [[f64; 3]; 3] {
    let k = Embodiment::builtin(RobotId::Dingo).intrinsics();
    [[k.fx, 0.0, k.cx], [0.0, k.fy, k.cy], [0.0, 0.0, 1.0]]
}

fn ok(r: Reply) -> Value {
    assert_eq!(r.status, 200, "{:?}", r.body);
    r.body
}

fn floats(v: &Value) -> Vec<f32> {
    match v {
        Value::Array(a) => a.iter().flat_map(floats).collect(),
        Value::Number(n) => vec![n.as_f64().unwrap() as f32],
        other => panic!("not a number: {other}"),
    }
}

/// The decision `eval` makes on the frames as the server received them, each seen alone
/// through Dingo's camera as its embodiment defines it (a virtual one).
fn expected(
    policy: &Policy,
    frames: &[Frame],
    goals: &[[f64; 2]],
    seed: u64,
) -> (Vec<f32>, Vec<f32>, Vec<usize>) {
    let dingo = Embodiment::builtin(RobotId::Dingo);
    expected_through(policy, frames, goals, seed, dingo.camera.virtual_forward_m)
}

/// [`expected`], with the policy seeing each frame alone through a virtual camera at
/// `forward_m` where given.
fn expected_through(
    policy: &Policy,
    frames: &[Frame],
    goals: &[[f64; 2]],
    seed: u64,
    forward_m: Option<f64>,
) -> (Vec<f32>, Vec<f32>, Vec<usize>) {
    let dingo = Embodiment::builtin(RobotId::Dingo);
    let k = dingo.intrinsics();
    let depth: Vec<f32> = frames
        .iter()
        .flat_map(|f| {
            let q: Vec<f32> = f
                .depth_m
                .iter()
                .map(|d| f32::from((d * 10_000.0).round() as u16) / 10_000.0)
                .collect();
            let image = remap_depth(&q, &k, &k, DEFAULT_MIN_DEPTH, 5.0);
            match forward_m {
                Some(m) => VirtualCamera::new(m)
                    .observe(&image, k, &dingo.body, [0.0; 2], 0.0)
                    .unwrap(),
                None => image,
            }
        })
        .collect();
    let b = frames.len();
    let depth = Tensor::from_vec(depth, (b, 1, 48, 64), &Device::Cpu).unwrap();
    let g: Vec<f32> = goals
        .iter()
        .flat_map(|g| [g[0] as f32, g[1] as f32])
        .collect();
    let g = Tensor::from_vec(g, (b, 2), &Device::Cpu).unwrap();
    let p = plan(policy, &depth, Some(&g), &vec![0; b], 8, seed, None).unwrap();
    let traj: Vec<f32> = p
        .candidates
        .iter()
        .flatten()
        .flatten()
        .flat_map(|w| [w[0], w[1], 0.0])
        .collect();
    let values: Vec<f32> = p.values.iter().flatten().copied().collect();
    (traj, values, p.best)
}

#[test]
fn a_navdp_client_gets_the_evaluators_decision_in_navdps_shapes() {
    let s = start(quiet());
    let client = NavdpClient::new(s.addr);
    let reset = ok(client.reset(policy_intrinsic(), 2).unwrap());
    assert_eq!(reset["batch_size"], 2);
    let (frames, goals) = observations();
    let reply = ok(client.pointgoal_step(&frames, &goals, None).unwrap());
    let traj = reply["trajectory"].as_array().unwrap();
    assert_eq!(traj.len(), 2);
    assert!(
        traj.iter()
            .all(|t| t.as_array().unwrap().len() == 24 && t[0].as_array().unwrap().len() == 3)
    );
    let all = reply["all_trajectory"].as_array().unwrap();
    assert!(all.iter().all(|s| s.as_array().unwrap().len() == 8));
    assert_eq!(floats(&reply["all_values"]).len(), 16);
    assert_eq!(reply["guided"], json!([false, false]));

    let policy = load_policy(&checkpoint()).unwrap();
    let seed = reply["seed"].as_u64().unwrap();
    let (want_traj, want_values, best) = expected(&policy, &frames, &goals, seed);
    let got = floats(&reply["all_trajectory"]);
    let diff = got
        .iter()
        .zip(&want_traj)
        .map(|(a, b)| (a - b).abs())
        .fold(0.0, f32::max);
    assert!(
        diff < 1e-5,
        "all_trajectory differs from eval's decision by {diff}"
    );
    let values = floats(&reply["all_values"]);
    assert!(
        values
            .iter()
            .zip(&want_values)
            .all(|(a, b)| (a - b).abs() < 1e-5)
    );
    for (i, &j) in best.iter().enumerate() {
        assert_eq!(traj[i], all[i][j], "env {i} did not get its best candidate");
    }

    // The goal-agnostic step needs no goal_data and answers in the same layout.
    let parts = step_parts(&frames, None, None).unwrap();
    let reply = ok(client.post_multipart("/nogoal_step", &parts).unwrap());
    assert_eq!(floats(&reply["trajectory"]).len(), 2 * 24 * 3);
}

#[test]
fn a_camera_of_another_resolution_and_intrinsics_is_mapped_onto_the_policys() {
    let s = start(quiet());
    let client = NavdpClient::new(s.addr);
    // The reference robots' 640 x 360 camera, fx = 326.4: a wall 2 m ahead, floor nowhere.
    ok(client
        .reset(
            [[326.4, 0.0, 320.0], [0.0, 326.4, 180.0], [0.0, 0.0, 1.0]],
            1,
        )
        .unwrap());
    let frame = flat(640, 360, 2.0);
    let reply = ok(client
        .pointgoal_step(&[frame], &[[3.0, 0.0]], None)
        .unwrap());
    assert_eq!(floats(&reply["trajectory"]).len(), 72);
    assert!(
        floats(&reply["all_trajectory"])
            .iter()
            .all(|v| v.is_finite())
    );
}

#[track_caller]
fn refused(r: Reply, status: u16, needle: &str) {
    let message = r.body["error"].as_str().map(str::to_string);
    assert_eq!(r.status, status, "error {message:?}");
    let message = message.unwrap_or_else(|| panic!("no JSON error in a {status} reply"));
    assert!(message.contains(needle), "`{message}` lacks `{needle}`");
}

#[test]
fn malformed_requests_get_a_4xx_json_error_and_the_server_keeps_serving() {
    let s = start(ServerConfig {
        max_body_bytes: 1 << 20,
        request_timeout: std::time::Duration::from_secs(1),
        ..quiet()
    });
    let client = NavdpClient::new(s.addr);
    let (frames, goals) = observations();
    // A step before any reset.
    refused(
        client.pointgoal_step(&frames, &goals, None).unwrap(),
        409,
        "navigator_reset",
    );
    // Bad resets.
    refused(
        client
            .send("POST", "/navigator_reset", Some("application/json"), b"{")
            .unwrap(),
        400,
        "navigator_reset",
    );
    refused(
        client
            .post_json(
                "/navigator_reset",
                &json!({"intrinsic": [[0, 0, 1], [0, 1, 1], [0, 0, 1]]}),
            )
            .unwrap(),
        400,
        "focal",
    );
    refused(
        client
            .post_json(
                "/navigator_reset",
                &json!({"intrinsic": policy_intrinsic(), "batch_size": 1000}),
            )
            .unwrap(),
        400,
        "batch_size",
    );
    ok(client.reset(policy_intrinsic(), 2).unwrap());
    refused(
        client
            .post_json("/navigator_reset_env", &json!({"env_id": 2}))
            .unwrap(),
        400,
        "outside",
    );
    refused(
        client
            .post_json("/navigator_reset_env", &json!({"env": 0}))
            .unwrap(),
        400,
        "env_id",
    );

    let base = step_parts(&frames, Some(&goals), None).unwrap();
    let without = |name: &str| -> Vec<_> { base.iter().filter(|p| p.0 != name).cloned().collect() };
    let with = |name: &str, data: &[u8]| -> Vec<_> {
        base.iter()
            .map(|p| {
                if p.0 == name {
                    (p.0, p.1, p.2, data.to_vec())
                } else {
                    p.clone()
                }
            })
            .collect()
    };
    for name in ["image", "depth", "goal_data"] {
        refused(
            client
                .post_multipart("/pointgoal_step", &without(name))
                .unwrap(),
            400,
            name,
        );
    }
    refused(
        client
            .post_multipart("/pointgoal_step", &with("image", b"\xff\xd8\xffnot a jpeg"))
            .unwrap(),
        400,
        "JPEG",
    );
    refused(
        client
            .post_multipart("/pointgoal_step", &with("depth", b"not a png"))
            .unwrap(),
        400,
        "PNG",
    );
    // Wrong sizes: 47 rows cannot hold two stacked images; image and depth apart.
    let odd = flat(64, 47, 1.0);
    let odd_parts = step_parts(&[odd], Some(&[[1.0, 0.0]; 2]), None).unwrap();
    refused(
        client
            .post_multipart("/pointgoal_step", &odd_parts)
            .unwrap(),
        400,
        "batch of 2",
    );
    let small = flat(32, 24, 1.0);
    let jpeg_small = step_parts(&[small.clone(), small], None, None).unwrap()[0]
        .3
        .clone();
    refused(
        client
            .post_multipart("/pointgoal_step", &with("image", &jpeg_small))
            .unwrap(),
        400,
        "one camera",
    );
    // Goals: a batch mismatch and non-finite values (NaN as Python's json writes it, 1e999).
    refused(
        client
            .post_multipart(
                "/pointgoal_step",
                &with("goal_data", br#"{"goal_x": [1], "goal_y": [1]}"#),
            )
            .unwrap(),
        400,
        "batch of 2",
    );
    refused(
        client
            .post_multipart(
                "/pointgoal_step",
                &with("goal_data", br#"{"goal_x": [NaN, 1], "goal_y": [1, 1]}"#),
            )
            .unwrap(),
        400,
        "goal_data",
    );
    refused(
        client
            .post_multipart(
                "/pointgoal_step",
                &with("goal_data", br#"{"goal_x": [1e999, 1], "goal_y": [1, 1]}"#),
            )
            .unwrap(),
        400,
        "goal",
    );
    refused(
        client
            .post_multipart(
                "/pointgoal_step",
                &[
                    base.clone(),
                    vec![("state_data", None, "text/plain", b"{}".to_vec())],
                ]
                .concat(),
            )
            .unwrap(),
        400,
        "state_data",
    );
    // Not multipart at all, too large, unknown route.
    refused(
        client
            .send("POST", "/pointgoal_step", Some("application/json"), b"{}")
            .unwrap(),
        400,
        "multipart",
    );
    let huge = vec![0u8; 2 << 20];
    let r = client
        .post_multipart("/pointgoal_step", &with("image", &huge))
        .unwrap();
    assert_eq!(r.status, 413, "{:?}", r.body);
    assert!(r.body["error"].is_string());
    refused(
        client.send("GET", "/navigator", None, b"").unwrap(),
        404,
        "no route",
    );

    // A body declared far over the limit is refused before any of it is read, and one
    // that never arrives times out (this server's time-out: 1 s).
    {
        use std::io::{Read, Write};
        for (declared, status) in [("1000000000000", "413"), ("1000", "408")] {
            let mut raw = std::net::TcpStream::connect(s.addr).unwrap();
            raw.set_read_timeout(Some(std::time::Duration::from_secs(20)))
                .unwrap();
            write!(
                raw,
                "POST /navigator_reset HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\n\
                 Content-Length: {declared}\r\n\r\n{{"
            )
            .unwrap();
            let start = std::time::Instant::now();
            let mut reply = [0u8; 256];
            let n = raw.read(&mut reply).unwrap();
            let head = String::from_utf8_lossy(&reply[..n]).into_owned();
            assert!(head.starts_with(&format!("HTTP/1.1 {status}")), "{head}");
            assert!(
                start.elapsed().as_secs() < 5,
                "{declared}: {:?}",
                start.elapsed()
            );
        }
    }

    // A client that goes away in the middle of its upload: the server's failure count
    // stays at zero (axum reports the cut body as a 500; it is the client's, a 400).
    {
        use std::io::Write;
        let mut raw = std::net::TcpStream::connect(s.addr).unwrap();
        let part = "--cut\r\nContent-Disposition: form-data; name=\"image\"; filename=\"a.jpg\"\r\n\
                    Content-Type: image/jpeg\r\n\r\n";
        write!(
            raw,
            "POST /pointgoal_step HTTP/1.1\r\nHost: x\r\nContent-Type: multipart/form-data; \
             boundary=cut\r\nContent-Length: 100000\r\n\r\n{part}"
        )
        .unwrap();
        raw.write_all(&[0xff; 512]).unwrap();
    }
    let start = std::time::Instant::now();
    let m = loop {
        let m = ok(client.send("GET", "/metrics", None, b"").unwrap());
        if m["endpoints"]["/pointgoal_step"]["requests"] == 15 {
            break m;
        }
        assert!(
            start.elapsed().as_secs() < 10,
            "the cut upload never ended: {m}"
        );
        std::thread::sleep(std::time::Duration::from_millis(20));
    };
    let step = &m["endpoints"]["/pointgoal_step"];
    assert_eq!(step["server_errors"], 0, "{m}");

    // Still serving, and the metrics counted the refusals.
    ok(client.pointgoal_step(&frames, &goals, None).unwrap());
    let m = ok(client.send("GET", "/metrics", None, b"").unwrap());
    let step = &m["endpoints"]["/pointgoal_step"];
    assert_eq!(step["requests"], 16, "{m}");
    assert_eq!(step["errors"], 15, "{m}");
    assert_eq!(step["server_errors"], 0, "{m}");
    assert!(step["p50_ms"].as_f64().unwrap() > 0.0);
    assert!(step["p99_ms"].as_f64().unwrap() >= step["p50_ms"].as_f64().unwrap());
}

#[test]
fn two_concurrent_clients_each_get_their_own_correct_decisions() {
    let s = start(quiet());
    ok(NavdpClient::new(s.addr)
        .reset(policy_intrinsic(), 2)
        .unwrap());
    let (frames, goals) = observations();
    let addr = s.addr;
    let clients: Vec<_> = [goals.clone(), vec![[1.0, -2.0], [4.0, 4.0]]]
        .into_iter()
        .map(|goals| {
            let frames = frames.clone();
            std::thread::spawn(move || {
                let client = NavdpClient::new(addr);
                (0..3)
                    .map(|_| {
                        (
                            goals.clone(),
                            ok(client.pointgoal_step(&frames, &goals, None).unwrap()),
                        )
                    })
                    .collect::<Vec<_>>()
            })
        })
        .collect();
    let replies: Vec<(Vec<[f64; 2]>, Value)> = clients
        .into_iter()
        .flat_map(|t| t.join().unwrap())
        .collect();
    let policy = load_policy(&checkpoint()).unwrap();
    let mut seeds: Vec<u64> = replies
        .iter()
        .map(|r| r.1["seed"].as_u64().unwrap())
        .collect();
    for (goals, reply) in &replies {
        let (want, _, _) = expected(&policy, &frames, goals, reply["seed"].as_u64().unwrap());
        let got = floats(&reply["all_trajectory"]);
        assert!(got.iter().zip(&want).all(|(a, b)| (a - b).abs() < 1e-5));
    }
    seeds.sort_unstable();
    seeds.dedup();
    assert_eq!(seeds.len(), 6, "every call samples with its own seed");
}

#[test]
fn guidance_state_is_kept_between_calls_and_cleared_on_reset() {
    let s = start(quiet());
    let client = NavdpClient::new(s.addr);
    ok(client.reset(policy_intrinsic(), 2).unwrap());
    let (frames, goals) = observations();
    let at = |x: f64| -> ([f64; 3], [f64; 4]) { ([x, 0.0, 0.0], [0.0, 0.0, 0.0, 1.0]) };
    let step = |poses: &[([f64; 3], [f64; 4])]| {
        ok(client.pointgoal_step(&frames, &goals, Some(poses)).unwrap())
    };
    // No previous chunk yet; then both envs have one.
    assert_eq!(step(&[at(0.0), at(0.0)])["guided"], json!([false, false]));
    assert_eq!(step(&[at(0.1), at(0.1)])["guided"], json!([true, true]));
    ok(client
        .post_json("/navigator_reset_env", &json!({"env_id": 1}))
        .unwrap());
    assert_eq!(step(&[at(0.2), at(0.2)])["guided"], json!([true, false]));
    // Without state_data nothing is guided, and a navigator reset forgets every chunk.
    let plain = ok(client.pointgoal_step(&frames, &goals, None).unwrap());
    assert_eq!(plain["guided"], json!([false, false]));
    ok(client.reset(policy_intrinsic(), 2).unwrap());
    assert_eq!(step(&[at(0.3), at(0.3)])["guided"], json!([false, false]));
}

#[test]
fn a_virtual_camera_is_what_the_policy_sees_through_the_server() {
    // Dingo's policy sees through the virtual camera its embodiment names, 0.0 m forward.
    let s = start(ServerConfig {
        rtc: None,
        ..quiet()
    });
    let client = NavdpClient::new(s.addr);
    ok(client.reset(policy_intrinsic(), 2).unwrap());
    let (frames, goals) = observations();
    let policy = load_policy(&checkpoint()).unwrap();
    let all = |reply: &Value| floats(&reply["all_trajectory"]);
    let close = |a: &[f32], b: &[f32]| a.iter().zip(b).all(|(x, y)| (x - y).abs() < 1e-5);
    // The decision on each frame alone through the virtual camera, or the real one, at the
    // reply's seed.
    let alone = |reply: &Value, forward_m| {
        let seed = reply["seed"].as_u64().unwrap();
        expected_through(&policy, &frames, &goals, seed, forward_m).0
    };
    let at = |x: f64| ([x, -2.0, 0.0], [0.0, 0.0, 0.0, 1.0]);
    // The first image of an episode is all its virtual camera has, wherever the robot is.
    let first = ok(client
        .pointgoal_step(&frames, &goals, Some(&[at(1.0), at(1.0)]))
        .unwrap());
    assert!(close(&all(&first), &alone(&first, Some(0.0))));
    assert!(!close(&all(&first), &alone(&first, None)));
    // A step without odometry is seen from its own image alone.
    let blind = ok(client.pointgoal_step(&frames, &goals, None).unwrap());
    assert!(close(&all(&blind), &alone(&blind, Some(0.0))));
    // With odometry the kept images add up: the same frame from a pose 0.5 m on is another
    // view than the frame alone.
    let second = ok(client
        .pointgoal_step(&frames, &goals, Some(&[at(1.5), at(1.5)]))
        .unwrap());
    assert!(!close(&all(&second), &alone(&second, Some(0.0))));
    // `dingo=off`: the policy sees the robot's own image.
    let own = start(ServerConfig {
        virtual_camera: vec!["dingo=off".parse().unwrap()],
        rtc: None,
        ..quiet()
    });
    let client = NavdpClient::new(own.addr);
    ok(client.reset(policy_intrinsic(), 2).unwrap());
    let real = ok(client
        .pointgoal_step(&frames, &goals, Some(&[at(1.0), at(1.0)]))
        .unwrap());
    assert!(close(&all(&real), &alone(&real, None)));
    // A mount built in code is held to the rule a parsed one is.
    let far = ServerConfig {
        virtual_camera: vec![VirtualMount {
            robot: RobotId::Dingo,
            forward_m: Some(3.0),
        }],
        ..quiet()
    };
    let e = Server::new(policy, far).err().unwrap().to_string();
    assert!(e.contains("within ±2 m"), "{e}");
}

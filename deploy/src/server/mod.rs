//! The NavDP-compatible inference server (docs/METHOD.md §6): the HTTP API NavDP's clients speak,
//! on top of the same planning decision as `xnavdp eval` ([`crate::plan`]).
//!
//! - `POST /navigator_reset` JSON {intrinsic 3x3, batch_size, stop_threshold?, embodiment?}
//! - `POST /navigator_reset_env` JSON {env_id}
//! - `POST /pointgoal_step`, `POST /nogoal_step` multipart: `image` (JPEG), `depth` (16-bit
//!   PNG, metres × 10000), both with the batch stacked vertically; `goal_data` JSON
//!   {goal_x: [B], goal_y: [B]} (robot frame, metres); optional `state_data` JSON
//!   {robot_pos: [B][3], robot_quat: [B][4] xyzw} for RTC guidance.
//!   Reply {trajectory [B, 24, 3], all_trajectory [B, N, 24, 3], all_values [B, N], seed, guided}.
//! - `GET /metrics`: requests, errors and p50/p99 latency per endpoint.

pub mod bench;
pub mod client;
pub mod metrics;
pub mod request;

use std::future::Future;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex, MutexGuard, PoisonError};
use std::time::Instant;

use axum::Router;
use axum::body::Bytes;
use axum::extract::multipart::MultipartRejection;
use axum::extract::rejection::BytesRejection;
use axum::extract::{DefaultBodyLimit, Multipart, Request, State};
use axum::http::StatusCode;
use axum::middleware::Next;
use axum::response::{IntoResponse, Response};
use axum::routing::{get, post};
use candle_core::Tensor;
use serde::Serialize;
use serde_json::{Value, json};
use xnavdp_env::embodiment::Embodiment;
use xnavdp_policy::config::ConfigError;
use xnavdp_policy::model::Policy;
use xnavdp_scenes::camera::{DEFAULT_MIN_DEPTH, Intrinsics, remap_depth};
use xnavdp_scenes::virtual_camera::{VirtualCamera, VirtualMount};
use xnavdp_scenes::{RobotBody, RobotId};

use crate::plan::plan;
use crate::rtc::{ChunkMemory, Pose2, RtcConfig, guidance};
use metrics::Metrics;
use request::{
    ApiError, Reset, ResetEnvRequest, ResetRequest, decode_depth_png, decode_jpeg, parse_goals,
    parse_state,
};

/// How the server plans and what it accepts.
#[derive(Debug, Clone)]
pub struct ServerConfig {
    /// The embodiment when a reset names none.
    pub robot: RobotId,
    /// Candidates per state (N of `all_trajectory`).
    pub candidates: usize,
    pub seed: u64,
    /// RTC guidance where a request carries `state_data`; `None` = never.
    pub rtc: Option<RtcConfig>,
    /// Per robot, the camera its policy sees through where it is not its embodiment's
    /// `camera.virtual_forward_m` (docs/METHOD.md, "Virtual camera"). A [`VirtualCamera`]'s
    /// images are kept across steps where requests carry `state_data` (odometry places
    /// them); a step without it is seen from its own image alone.
    pub virtual_camera: Vec<VirtualMount>,
    pub max_body_bytes: usize,
    /// Pixels of one stacked image.
    pub max_pixels: usize,
    pub max_batch: usize,
    /// A request (body and answer) that takes longer gets a 408: a client that declares a
    /// body and never sends it does not hold a connection.
    pub request_timeout: std::time::Duration,
    /// One stderr line per request.
    pub log_requests: bool,
}

impl Default for ServerConfig {
    fn default() -> Self {
        ServerConfig {
            robot: RobotId::Dingo,
            candidates: 8,
            seed: 0,
            rtc: Some(RtcConfig::default()),
            virtual_camera: Vec::new(),
            max_body_bytes: 32 << 20,
            max_pixels: 16 << 20,
            max_batch: 64,
            request_timeout: std::time::Duration::from_secs(30),
            log_requests: true,
        }
    }
}

#[derive(Debug, thiserror::Error)]
pub enum ServerError {
    #[error("server config: {0}")]
    Config(String),
    #[error("server config: {0}")]
    Rtc(#[from] ConfigError),
    #[error(transparent)]
    Io(#[from] std::io::Error),
}

/// The state of the clients' envs between a reset and the next.
#[derive(Debug, Clone)]
struct Navigator {
    reset: Reset,
    embodiment: RobotId,
    /// The embodiment's camera: what incoming depth is resampled onto.
    camera: Intrinsics,
    /// Per env: its chunk memory and how often it was reset (a step's commit is dropped when
    /// the env was reset while it planned).
    envs: Vec<(ChunkMemory, u64)>,
    /// Counts navigator resets, for the same reason.
    generation: u64,
    /// With a virtual camera for this embodiment: each env's kept images.
    views: Option<ServedViews>,
}

/// The virtual cameras of a navigator's envs (shared by the clones a step plans with).
#[derive(Debug, Clone)]
struct ServedViews {
    /// The embodiment's virtual camera with nothing kept: what a reset starts from.
    fresh: VirtualCamera,
    /// The embodiment's body, whose camera mount took the images.
    body: RobotBody,
    cameras: Arc<Mutex<Vec<VirtualCamera>>>,
}

/// The shared state behind every route.
pub struct Server {
    policy: Arc<Policy>,
    config: ServerConfig,
    navigator: Mutex<Option<Navigator>>,
    metrics: Mutex<Metrics>,
    calls: AtomicU64,
    resets: AtomicU64,
}

/// A lock that a panicked holder does not make unusable: the guarded values stay valid.
fn lock<T>(m: &Mutex<T>) -> MutexGuard<'_, T> {
    m.lock().unwrap_or_else(PoisonError::into_inner)
}

/// The step reply, in NavDP's layout (the third channel is 0: we plan (x, y)).
#[derive(Debug, Clone, Serialize)]
pub struct StepReply {
    pub trajectory: Vec<Vec<[f32; 3]>>,
    pub all_trajectory: Vec<Vec<Vec<[f32; 3]>>>,
    pub all_values: Vec<Vec<f32>>,
    /// The sampling seed of this call: `plan` with it reproduces the reply.
    pub seed: u64,
    /// Which envs were guided toward their previous chunk.
    pub guided: Vec<bool>,
}

/// A step's input on the policy's side.
struct Observation {
    /// [B, 1, h, w] metres on the policy's camera.
    depth: Tensor,
    /// [B, 2] robot frame (zeros for a goal-agnostic step).
    goals: Tensor,
    poses: Vec<Option<Pose2>>,
}

/// The parts of a step request that we read.
#[derive(Default)]
struct Parts {
    image: Option<Bytes>,
    depth: Option<Bytes>,
    goal: Option<Bytes>,
    state: Option<Bytes>,
}

impl Server {
    pub fn new(policy: Policy, config: ServerConfig) -> Result<Server, ServerError> {
        if config.candidates == 0 || config.max_batch == 0 {
            return Err(ServerError::Config(
                "candidates and max_batch must be ≥ 1".into(),
            ));
        }
        if let Some(rtc) = &config.rtc {
            rtc.validate()?;
        }
        for m in &config.virtual_camera {
            VirtualMount::new(m.robot, m.forward_m)
                .map_err(|e| ServerError::Config(format!("{}: {e}", m.robot.as_str())))?;
        }
        let c = policy.config();
        for robot in RobotId::ALL {
            let k = Embodiment::builtin(robot).intrinsics();
            if (k.width as usize, k.height as usize) != (c.depth_width, c.depth_height) {
                return Err(ServerError::Config(format!(
                    "{robot:?}'s camera is {}x{}, the policy's {}x{}",
                    k.width, k.height, c.depth_width, c.depth_height
                )));
            }
        }
        Ok(Server {
            policy: Arc::new(policy),
            config,
            navigator: Mutex::new(None),
            metrics: Mutex::new(Metrics::default()),
            calls: AtomicU64::new(0),
            resets: AtomicU64::new(0),
        })
    }

    pub fn config(&self) -> &ServerConfig {
        &self.config
    }

    fn reset(&self, body: &[u8]) -> Result<Value, ApiError> {
        let reset = ResetRequest::parse(body, self.config.max_batch)?;
        let embodiment = reset.embodiment.unwrap_or(self.config.robot);
        let batch = reset.batch;
        let body = Embodiment::builtin(embodiment).seen_through(&self.config.virtual_camera);
        let views = body.virtual_camera().map(|fresh| ServedViews {
            cameras: Arc::new(Mutex::new(vec![fresh.clone(); batch])),
            fresh,
            body: body.body,
        });
        *lock(&self.navigator) = Some(Navigator {
            views,
            reset,
            embodiment,
            camera: body.intrinsics(),
            envs: vec![(ChunkMemory::default(), 0); batch],
            generation: self.resets.fetch_add(1, Ordering::Relaxed) + 1,
        });
        Ok(json!({
            "algo": "xnavdp",
            "batch_size": batch,
            "embodiment": embodiment.as_str(),
            "candidates": self.config.candidates,
        }))
    }

    fn reset_env(&self, body: &[u8]) -> Result<Value, ApiError> {
        let r: ResetEnvRequest = serde_json::from_slice(body)
            .map_err(|e| ApiError::bad(format!("navigator_reset_env body: {e}")))?;
        let mut nav = lock(&self.navigator);
        let nav = nav.as_mut().ok_or_else(not_reset)?;
        let batch = nav.envs.len();
        let env = nav.envs.get_mut(r.env_id).ok_or_else(|| {
            ApiError::bad(format!(
                "env_id {} is outside the batch of {batch}",
                r.env_id
            ))
        })?;
        env.0.clear();
        env.1 += 1;
        if let Some(views) = &nav.views {
            lock(&views.cameras)[r.env_id] = views.fresh.clone();
        }
        Ok(json!({ "algo": "xnavdp", "env_id": r.env_id }))
    }

    /// The request's depth on the policy's camera, its goals and poses, checked against the
    /// navigator's batch.
    fn observation(
        &self,
        nav: &Navigator,
        parts: Parts,
        goal_conditioned: bool,
    ) -> Result<Observation, ApiError> {
        let b = nav.reset.batch;
        let missing = |name: &str| ApiError::bad(format!("the multipart part `{name}` is missing"));
        let limit = self.config.max_pixels;
        let image = decode_jpeg(&parts.image.ok_or_else(|| missing("image"))?, limit)?;
        let depth = decode_depth_png(&parts.depth.ok_or_else(|| missing("depth"))?, limit)?;
        if (image.width, image.height) != (depth.width, depth.height) {
            return Err(ApiError::bad(format!(
                "image is {}x{} but depth is {}x{}: both come from one camera",
                image.width, image.height, depth.width, depth.height
            )));
        }
        let h = depth.env_height("depth", b)?;
        let goals = if goal_conditioned {
            parse_goals(&parts.goal.ok_or_else(|| missing("goal_data"))?, b)?
        } else {
            vec![[0.0; 2]; b]
        };
        let poses: Vec<Option<Pose2>> = match parts.state {
            Some(s) => parse_state(&s, b)?.into_iter().map(Some).collect(),
            None => vec![None; b],
        };
        let c = nav.reset.camera;
        let source = Intrinsics {
            width: depth.width as u32,
            height: h as u32,
            fx: c.fx,
            fy: c.fy,
            cx: c.cx,
            cy: c.cy,
        };
        let target = nav.camera;
        let max_depth = self.policy.config().depth_max_m as f32;
        let mut pixels = Vec::with_capacity(b * target.pixel_count());
        for (i, pose) in poses.iter().enumerate() {
            let mut image = remap_depth(
                depth.env(i, h),
                &source,
                &target,
                DEFAULT_MIN_DEPTH,
                max_depth,
            );
            if let Some(views) = &nav.views {
                let seen = |camera: &mut VirtualCamera, p: Pose2| {
                    camera
                        .observe(&image, target, &views.body, p.xy, p.yaw)
                        .map_err(|e| ApiError::internal(e.to_string()))
                };
                image = match pose {
                    Some(p) => seen(&mut lock(&views.cameras)[i], *p)?,
                    None => seen(
                        &mut views.fresh.clone(),
                        Pose2 {
                            xy: [0.0; 2],
                            yaw: 0.0,
                        },
                    )?,
                };
            }
            pixels.extend(image);
        }
        let device = self.policy.device();
        let internal = |e: candle_core::Error| ApiError::internal(e.to_string());
        let shape = (b, 1, target.height as usize, target.width as usize);
        let depth_t = Tensor::from_vec(pixels, shape, device).map_err(internal)?;
        let flat_goals: Vec<f32> = goals.iter().flatten().copied().collect();
        let goals_t = Tensor::from_vec(flat_goals, (b, 2), device).map_err(internal)?;

        Ok(Observation {
            depth: depth_t,
            goals: goals_t,
            poses,
        })
    }

    /// One planning decision for the batch in `parts` (blocking: decoding and inference).
    fn step(&self, parts: Parts, goal_conditioned: bool) -> Result<StepReply, ApiError> {
        let nav = lock(&self.navigator).clone().ok_or_else(not_reset)?;
        let b = nav.reset.batch;
        let Observation {
            depth: depth_t,
            goals: goals_t,
            poses,
        } = self.observation(&nav, parts, goal_conditioned)?;
        let device = self.policy.device();
        let internal = |e: xnavdp_policy::config::PolicyError| ApiError::internal(e.to_string());
        let n = self.config.candidates;
        let mut memories: Vec<ChunkMemory> = nav.envs.iter().map(|e| e.0.clone()).collect();
        let rtc = self.config.rtc.as_ref().filter(|_| goal_conditioned);
        let guide = match rtc {
            Some(rtc) => {
                for (m, pose) in memories.iter_mut().zip(&poses) {
                    if let Some(p) = pose {
                        m.observe(*p, rtc);
                    }
                }
                let envs: Vec<(&ChunkMemory, Option<Pose2>)> =
                    memories.iter().zip(poses.iter().copied()).collect();
                let scale = self.policy.config().action_scale;
                guidance(rtc, &envs, n, scale, device).map_err(internal)?
            }
            None => None,
        };
        let guided: Vec<bool> = match &guide {
            Some(g) => {
                let w: Vec<Vec<f32>> = g.weights.to_vec2().map_err(|e| internal(e.into()))?;
                w.iter().map(|row| row.iter().any(|&x| x > 0.0)).collect()
            }
            None => vec![false; b],
        };
        let call = self.calls.fetch_add(1, Ordering::Relaxed);
        let seed = self.config.seed.wrapping_mul(1_000_003).wrapping_add(call);
        let ids = vec![nav.embodiment.index() as u32; b];
        let goals_arg = goal_conditioned.then_some(&goals_t);
        let decision = plan(
            &self.policy,
            &depth_t,
            goals_arg,
            &ids,
            n,
            seed,
            guide.as_ref(),
        )
        .map_err(internal)?;
        let mut chosen = decision.chosen();
        if let Some(t) = nav.reset.stop_threshold {
            for (i, chunk) in chosen.iter_mut().enumerate() {
                let j = decision.best[i];
                if f64::from(decision.values[i][j]) < t {
                    chunk.iter_mut().for_each(|p| *p = [0.0, 0.0]);
                }
            }
        }
        if rtc.is_some() {
            let mut current = lock(&self.navigator);
            if let Some(now) = current
                .as_mut()
                .filter(|now| now.generation == nav.generation)
            {
                for (i, (m, pose)) in memories.iter_mut().zip(&poses).enumerate() {
                    if let Some(p) = pose
                        && now.envs[i].1 == nav.envs[i].1
                    {
                        m.commit(*p, &chosen[i]);
                        now.envs[i].0 = m.clone();
                    }
                }
            }
        }
        let three = |p: [f64; 2]| [p[0] as f32, p[1] as f32, 0.0];
        Ok(StepReply {
            trajectory: chosen
                .iter()
                .map(|c| c.iter().map(|&p| three(p)).collect())
                .collect(),
            all_trajectory: decision
                .candidates
                .iter()
                .map(|state| {
                    state
                        .iter()
                        .map(|c| c.iter().map(|p| [p[0], p[1], 0.0]).collect())
                        .collect()
                })
                .collect(),
            all_values: decision.values,
            seed,
            guided,
        })
    }
}

fn not_reset() -> ApiError {
    ApiError {
        status: axum::http::StatusCode::CONFLICT,
        message: "no navigator yet: POST /navigator_reset first".into(),
    }
}

/// A body or multipart part that could not be read. axum answers a body that ends early
/// (a client that went away mid-upload) with a 500; that is the client's doing, a 400.
fn rejected(status: axum::http::StatusCode, text: String) -> ApiError {
    if status.is_server_error() {
        return ApiError::bad(format!("the request body could not be read: {text}"));
    }
    ApiError {
        status,
        message: text,
    }
}

fn body(r: Result<Bytes, BytesRejection>) -> Result<Bytes, ApiError> {
    r.map_err(|e| rejected(e.status(), e.body_text()))
}

async fn on_reset(
    State(s): State<Arc<Server>>,
    b: Result<Bytes, BytesRejection>,
) -> Result<axum::Json<Value>, ApiError> {
    s.reset(&body(b)?).map(axum::Json)
}

async fn on_reset_env(
    State(s): State<Arc<Server>>,
    b: Result<Bytes, BytesRejection>,
) -> Result<axum::Json<Value>, ApiError> {
    s.reset_env(&body(b)?).map(axum::Json)
}

async fn read_parts(m: Result<Multipart, MultipartRejection>) -> Result<Parts, ApiError> {
    let mut m = m.map_err(|e| rejected(e.status(), e.body_text()))?;
    let mut parts = Parts::default();
    while let Some(field) = m
        .next_field()
        .await
        .map_err(|e| rejected(e.status(), e.body_text()))?
    {
        let name = field.name().unwrap_or_default().to_string();
        let data = field
            .bytes()
            .await
            .map_err(|e| rejected(e.status(), e.body_text()))?;
        match name.as_str() {
            "image" => parts.image = Some(data),
            "depth" => parts.depth = Some(data),
            "goal_data" => parts.goal = Some(data),
            "state_data" => parts.state = Some(data),
            // rgb_time, depth_time and whatever else a client adds.
            _ => {}
        }
    }
    Ok(parts)
}

async fn step(
    s: Arc<Server>,
    m: Result<Multipart, MultipartRejection>,
    goal_conditioned: bool,
) -> Result<axum::Json<StepReply>, ApiError> {
    let parts = read_parts(m).await?;
    tokio::task::spawn_blocking(move || s.step(parts, goal_conditioned))
        .await
        .map_err(|e| ApiError::internal(format!("planning failed: {e}")))?
        .map(axum::Json)
}

async fn on_pointgoal(
    State(s): State<Arc<Server>>,
    m: Result<Multipart, MultipartRejection>,
) -> Result<axum::Json<StepReply>, ApiError> {
    step(s, m, true).await
}

async fn on_nogoal(
    State(s): State<Arc<Server>>,
    m: Result<Multipart, MultipartRejection>,
) -> Result<axum::Json<StepReply>, ApiError> {
    step(s, m, false).await
}

async fn on_metrics(State(s): State<Arc<Server>>) -> axum::Json<Value> {
    axum::Json(json!({ "endpoints": lock(&s.metrics).report() }))
}

async fn on_unknown(request: Request) -> ApiError {
    ApiError {
        status: axum::http::StatusCode::NOT_FOUND,
        message: format!("no route {} {}", request.method(), request.uri().path()),
    }
}

const ROUTES: [&str; 5] = [
    "/navigator_reset",
    "/navigator_reset_env",
    "/pointgoal_step",
    "/nogoal_step",
    "/metrics",
];

/// Refuses a declared body over the limit before reading any of it (413), and answers a
/// request that is not done within the time-out with a 408.
async fn guard(State(s): State<Arc<Server>>, request: Request, next: Next) -> Response {
    let declared = request
        .headers()
        .get(axum::http::header::CONTENT_LENGTH)
        .and_then(|v| v.to_str().ok())
        .and_then(|v| v.parse::<u64>().ok());
    let limit = s.config.max_body_bytes as u64;
    if declared.is_some_and(|n| n > limit) {
        return ApiError {
            status: StatusCode::PAYLOAD_TOO_LARGE,
            message: format!("the request declares more than the {limit}-byte body limit"),
        }
        .into_response();
    }
    match tokio::time::timeout(s.config.request_timeout, next.run(request)).await {
        Ok(response) => response,
        Err(_) => ApiError {
            status: StatusCode::REQUEST_TIMEOUT,
            message: format!(
                "the request was not done within {:.0} s",
                s.config.request_timeout.as_secs_f64()
            ),
        }
        .into_response(),
    }
}

/// Records every reply's status and latency, and logs it.
async fn track(State(s): State<Arc<Server>>, request: Request, next: Next) -> Response {
    let path = request.uri().path().to_string();
    let method = request.method().clone();
    let start = Instant::now();
    let response = next.run(request).await;
    let took = start.elapsed();
    let status = response.status();
    let known = ROUTES
        .iter()
        .find(|r| **r == path)
        .copied()
        .unwrap_or("other");
    lock(&s.metrics).record(known, status.as_u16(), took);
    if s.config.log_requests {
        tracing::info!(
            "{method} {path} {} {:.1} ms",
            status.as_u16(),
            took.as_secs_f64() * 1e3
        );
    }
    response
}

/// The routes over `server`.
pub fn router(server: Arc<Server>) -> Router {
    let limit = server.config.max_body_bytes;
    Router::new()
        .route("/navigator_reset", post(on_reset))
        .route("/navigator_reset_env", post(on_reset_env))
        .route("/pointgoal_step", post(on_pointgoal))
        .route("/nogoal_step", post(on_nogoal))
        .route("/metrics", get(on_metrics))
        .fallback(on_unknown)
        .layer(axum::middleware::from_fn_with_state(server.clone(), guard))
        .layer(axum::middleware::from_fn_with_state(server.clone(), track))
        .layer(DefaultBodyLimit::max(limit))
        .with_state(server)
}

/// Serves `server` on `listener` until `shutdown` resolves.
pub async fn serve(
    listener: tokio::net::TcpListener,
    server: Arc<Server>,
    shutdown: impl Future<Output = ()> + Send + 'static,
) -> Result<(), ServerError> {
    axum::serve(listener, router(server))
        .with_graceful_shutdown(shutdown)
        .await?;
    Ok(())
}

//! A small blocking NavDP client, written from the API description alone (multipart JPEG +
//! 16-bit PNG over HTTP on `ureq`): what the tests and the server benchmark talk to the
//! server with, and an example of what a robot-side client sends.

use std::net::SocketAddr;
use std::time::Duration;

use serde_json::{Value, json};

use super::request::DEPTH_UNITS_PER_M;

#[derive(Debug, thiserror::Error)]
pub enum ClientError {
    #[error("HTTP: {0}")]
    Http(#[from] ureq::Error),
    #[error("encoding the request: {0}")]
    Encode(String),
}

/// A reply: the status and the JSON body.
#[derive(Debug, Clone, PartialEq)]
pub struct Reply {
    pub status: u16,
    pub body: Value,
}

/// One env's camera frame: a BGR image (as OpenCV holds it) and depth in metres, same size.
#[derive(Debug, Clone)]
pub struct Frame {
    pub width: usize,
    pub height: usize,
    pub bgr: Vec<u8>,
    pub depth_m: Vec<f32>,
}

/// One multipart part: name, optional file name, content type, bytes.
pub type Part<'a> = (&'a str, Option<&'a str>, &'a str, Vec<u8>);

/// JPEG of the frames stacked vertically (channel order kept, as OpenCV's imencode does).
pub fn encode_jpeg(frames: &[Frame]) -> Result<Vec<u8>, ClientError> {
    let (w, h) = stacked_size(frames)?;
    let pixels: Vec<u8> = frames.iter().flat_map(|f| f.bgr.iter().copied()).collect();
    let mut out = Vec::new();
    let side =
        |v: usize| u16::try_from(v).map_err(|_| ClientError::Encode("image too large".into()));
    jpeg_encoder::Encoder::new(&mut out, 90)
        .encode(&pixels, side(w)?, side(h)?, jpeg_encoder::ColorType::Bgr)
        .map_err(|e| ClientError::Encode(e.to_string()))?;
    Ok(out)
}

/// 16-bit grey PNG of the frames' depth stacked vertically, metres × 10000.
pub fn encode_depth_png(frames: &[Frame]) -> Result<Vec<u8>, ClientError> {
    let (w, h) = stacked_size(frames)?;
    let units: Vec<u8> = frames
        .iter()
        .flat_map(|f| f.depth_m.iter())
        .flat_map(|&d| ((d * DEPTH_UNITS_PER_M).round().clamp(0.0, 65535.0) as u16).to_be_bytes())
        .collect();
    let mut out = Vec::new();
    let mut e = png::Encoder::new(&mut out, w as u32, h as u32);
    e.set_color(png::ColorType::Grayscale);
    e.set_depth(png::BitDepth::Sixteen);
    e.write_header()
        .and_then(|mut w| w.write_image_data(&units))
        .map_err(|e| ClientError::Encode(e.to_string()))?;
    Ok(out)
}

fn stacked_size(frames: &[Frame]) -> Result<(usize, usize), ClientError> {
    let first = frames
        .first()
        .ok_or_else(|| ClientError::Encode("no frames".into()))?;
    let same = frames.iter().all(|f| {
        (f.width, f.height) == (first.width, first.height)
            && f.bgr.len() == f.width * f.height * 3
            && f.depth_m.len() == f.width * f.height
    });
    if !same {
        return Err(ClientError::Encode(
            "frames differ in size or do not match it".into(),
        ));
    }
    Ok((first.width, first.height * frames.len()))
}

/// A multipart/form-data body and its content type.
pub fn multipart(parts: &[Part<'_>]) -> (String, Vec<u8>) {
    let boundary = "xnavdp-boundary-7d1f2c";
    let mut body = Vec::new();
    for (name, file, content_type, data) in parts {
        body.extend_from_slice(format!("--{boundary}\r\n").as_bytes());
        let disposition = match file {
            Some(f) => {
                format!("Content-Disposition: form-data; name=\"{name}\"; filename=\"{f}\"\r\n")
            }
            None => format!("Content-Disposition: form-data; name=\"{name}\"\r\n"),
        };
        body.extend_from_slice(disposition.as_bytes());
        body.extend_from_slice(format!("Content-Type: {content_type}\r\n\r\n").as_bytes());
        body.extend_from_slice(data);
        body.extend_from_slice(b"\r\n");
    }
    body.extend_from_slice(format!("--{boundary}--\r\n").as_bytes());
    (format!("multipart/form-data; boundary={boundary}"), body)
}

/// The request parts of a step: image, depth, goals (when given) and poses (when given).
pub fn step_parts(
    frames: &[Frame],
    goals: Option<&[[f64; 2]]>,
    poses: Option<&[([f64; 3], [f64; 4])]>,
) -> Result<Vec<Part<'static>>, ClientError> {
    let mut parts: Vec<Part<'static>> = vec![
        (
            "image",
            Some("image.jpg"),
            "image/jpeg",
            encode_jpeg(frames)?,
        ),
        (
            "depth",
            Some("depth.png"),
            "image/png",
            encode_depth_png(frames)?,
        ),
    ];
    if let Some(goals) = goals {
        let x: Vec<f64> = goals.iter().map(|g| g[0]).collect();
        let y: Vec<f64> = goals.iter().map(|g| g[1]).collect();
        let text = json!({ "goal_x": x, "goal_y": y }).to_string();
        parts.push(("goal_data", None, "text/plain", text.into_bytes()));
    }
    if let Some(poses) = poses {
        let pos: Vec<[f64; 3]> = poses.iter().map(|p| p.0).collect();
        let quat: Vec<[f64; 4]> = poses.iter().map(|p| p.1).collect();
        let text = json!({ "robot_pos": pos, "robot_quat": quat }).to_string();
        parts.push(("state_data", None, "text/plain", text.into_bytes()));
    }
    Ok(parts)
}

/// A client of one server, on a `ureq` agent (connections kept alive between requests).
#[derive(Debug, Clone)]
pub struct NavdpClient {
    base: String,
    agent: ureq::Agent,
}

/// The most a reply body may hold.
const MAX_REPLY_BYTES: u64 = 64 << 20;
/// Bodies above this size ask for `100 Continue` first.
const EXPECT_CONTINUE_BYTES: usize = 1 << 20;

impl NavdpClient {
    pub fn new(addr: SocketAddr) -> NavdpClient {
        let agent = ureq::Agent::config_builder()
            .http_status_as_error(false)
            .timeout_global(Some(Duration::from_secs(120)))
            .build()
            .into();
        NavdpClient {
            base: format!("http://{addr}"),
            agent,
        }
    }

    /// Any request; the reply's status whatever it is, and its body as JSON (as a string
    /// when it is not JSON, null when empty).
    pub fn send(
        &self,
        method: &str,
        path: &str,
        content_type: Option<&str>,
        body: &[u8],
    ) -> Result<Reply, ClientError> {
        let mut request = ureq::http::Request::builder()
            .method(method)
            .uri(format!("{}{path}", self.base));
        if let Some(t) = content_type {
            request = request.header("Content-Type", t);
        }
        // A large body waits for the server's go-ahead, so that a server refusing its size
        // (413) answers before the upload instead of cutting it off mid-way.
        if body.len() > EXPECT_CONTINUE_BYTES {
            request = request.header("Expect", "100-continue");
        }
        let request = request
            .body(body)
            .map_err(|e| ClientError::Encode(e.to_string()))?;
        let mut reply = self.agent.run(request)?;
        let status = reply.status().as_u16();
        let bytes = reply
            .body_mut()
            .with_config()
            .limit(MAX_REPLY_BYTES)
            .read_to_vec()?;
        let body = if bytes.is_empty() {
            Value::Null
        } else {
            serde_json::from_slice(&bytes)
                .unwrap_or_else(|_| Value::String(String::from_utf8_lossy(&bytes).into()))
        };
        Ok(Reply { status, body })
    }

    pub fn post_json(&self, path: &str, value: &Value) -> Result<Reply, ClientError> {
        self.send(
            "POST",
            path,
            Some("application/json"),
            value.to_string().as_bytes(),
        )
    }

    pub fn post_multipart(&self, path: &str, parts: &[Part<'_>]) -> Result<Reply, ClientError> {
        let (content_type, body) = multipart(parts);
        self.send("POST", path, Some(&content_type), &body)
    }

    /// `/navigator_reset` with a 3x3 intrinsic matrix.
    pub fn reset(&self, intrinsic: [[f64; 3]; 3], batch: usize) -> Result<Reply, ClientError> {
        self.post_json(
            "/navigator_reset",
            &json!({ "intrinsic": intrinsic, "batch_size": batch }),
        )
    }

    /// `/pointgoal_step` for the stacked frames.
    pub fn pointgoal_step(
        &self,
        frames: &[Frame],
        goals: &[[f64; 2]],
        poses: Option<&[([f64; 3], [f64; 4])]>,
    ) -> Result<Reply, ClientError> {
        self.post_multipart("/pointgoal_step", &step_parts(frames, Some(goals), poses)?)
    }
}

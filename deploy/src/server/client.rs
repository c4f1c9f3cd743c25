//! A small blocking NavDP client, written from the API description alone (multipart JPEG +
//! 16-bit PNG over HTTP/1.1): what the tests and the server benchmark talk to the server with,
//! and an example of what a robot-side client sends.

use std::io::{Read, Write};
use std::net::{SocketAddr, TcpStream};
use std::time::Duration;

use serde_json::{Value, json};

use super::request::DEPTH_UNITS_PER_M;

#[derive(Debug, thiserror::Error)]
pub enum ClientError {
    #[error("connection: {0}")]
    Io(#[from] std::io::Error),
    #[error("malformed HTTP reply: {0}")]
    Reply(String),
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

/// A client of one server.
#[derive(Debug, Clone)]
pub struct NavdpClient {
    addr: SocketAddr,
}

impl NavdpClient {
    pub fn new(addr: SocketAddr) -> NavdpClient {
        NavdpClient { addr }
    }

    /// Any request; one connection each (`Connection: close`).
    pub fn send(
        &self,
        method: &str,
        path: &str,
        content_type: Option<&str>,
        body: &[u8],
    ) -> Result<Reply, ClientError> {
        let mut stream = TcpStream::connect(self.addr)?;
        stream.set_read_timeout(Some(Duration::from_secs(120)))?;
        let mut head = format!(
            "{method} {path} HTTP/1.1\r\nHost: {}\r\nConnection: close\r\nContent-Length: {}\r\n",
            self.addr,
            body.len()
        );
        if let Some(t) = content_type {
            head.push_str(&format!("Content-Type: {t}\r\n"));
        }
        head.push_str("\r\n");
        stream.write_all(head.as_bytes())?;
        // A server may refuse a body early (413) and close; its reply is still readable.
        let _ = stream.write_all(body);
        let mut raw = Vec::new();
        stream.read_to_end(&mut raw)?;
        parse_reply(&raw)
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

/// Status and JSON body of a raw HTTP/1.1 reply (content-length or chunked).
fn parse_reply(raw: &[u8]) -> Result<Reply, ClientError> {
    let bad = |m: &str| ClientError::Reply(m.to_string());
    let split = raw
        .windows(4)
        .position(|w| w == b"\r\n\r\n")
        .ok_or_else(|| bad("no end of headers"))?;
    let head = String::from_utf8_lossy(&raw[..split]).to_string();
    let mut lines = head.lines();
    let status: u16 = lines
        .next()
        .and_then(|l| l.split_whitespace().nth(1))
        .and_then(|s| s.parse().ok())
        .ok_or_else(|| bad("no status line"))?;
    let chunked = lines.any(|l| {
        let l = l.to_ascii_lowercase();
        l.starts_with("transfer-encoding:") && l.contains("chunked")
    });
    let mut body = raw[split + 4..].to_vec();
    if chunked {
        let mut out = Vec::new();
        let mut rest = &body[..];
        loop {
            let end = rest
                .windows(2)
                .position(|w| w == b"\r\n")
                .ok_or_else(|| bad("chunk size"))?;
            let size = usize::from_str_radix(String::from_utf8_lossy(&rest[..end]).trim(), 16)
                .map_err(|_| bad("chunk size"))?;
            if size == 0 {
                break;
            }
            let data = rest
                .get(end + 2..end + 2 + size)
                .ok_or_else(|| bad("short chunk"))?;
            out.extend_from_slice(data);
            rest = rest
                .get(end + 4 + size..)
                .ok_or_else(|| bad("short chunk"))?;
        }
        body = out;
    }
    let body = if body.is_empty() {
        Value::Null
    } else {
        serde_json::from_slice(&body)
            .unwrap_or_else(|_| Value::String(String::from_utf8_lossy(&body).into()))
    };
    Ok(Reply { status, body })
}

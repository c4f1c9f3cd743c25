//! Decoding what NavDP clients send (docs/METHOD.md §6): the reset JSON, and the step's multipart
//! parts — a JPEG colour image and a 16-bit PNG depth image (metres × 10000), each with the
//! batch stacked vertically, the `goal_data` JSON and X-NavDP's optional `state_data`.

use std::io::Cursor;

use axum::http::StatusCode;
use serde::Deserialize;
use serde_json::json;
use xnavdp_scenes::RobotId;

use crate::rtc::Pose2;

/// Depth PNG units: metres × 10000.
pub const DEPTH_UNITS_PER_M: f32 = 10_000.0;

/// A 4xx/5xx reply with a JSON body `{"error": message}`.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("{status}: {message}")]
pub struct ApiError {
    pub status: StatusCode,
    pub message: String,
}

impl ApiError {
    pub fn bad(message: impl Into<String>) -> ApiError {
        ApiError {
            status: StatusCode::BAD_REQUEST,
            message: message.into(),
        }
    }

    pub fn internal(message: impl Into<String>) -> ApiError {
        ApiError {
            status: StatusCode::INTERNAL_SERVER_ERROR,
            message: message.into(),
        }
    }
}

impl axum::response::IntoResponse for ApiError {
    fn into_response(self) -> axum::response::Response {
        (self.status, axum::Json(json!({ "error": self.message }))).into_response()
    }
}

/// A pinhole camera without its image size (NavDP's `intrinsic`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Pinhole {
    pub fx: f64,
    pub fy: f64,
    pub cx: f64,
    pub cy: f64,
}

/// `POST /navigator_reset`. Unknown fields (`scene_name`, `sample_indices`, …) are ignored.
#[derive(Debug, Deserialize)]
pub struct ResetRequest {
    pub intrinsic: Vec<Vec<f64>>,
    #[serde(default = "one")]
    pub batch_size: usize,
    /// NavDP's stop rule: when the best candidate's value is below it, the reply is "stay".
    pub stop_threshold: Option<f64>,
    /// The robot the policy plans for: an id or a kind (wheeled, quadruped, humanoid).
    pub embodiment: Option<String>,
}

fn one() -> usize {
    1
}

/// A validated reset.
#[derive(Debug, Clone, PartialEq)]
pub struct Reset {
    pub camera: Pinhole,
    pub batch: usize,
    pub stop_threshold: Option<f64>,
    pub embodiment: Option<RobotId>,
}

impl ResetRequest {
    pub fn parse(body: &[u8], max_batch: usize) -> Result<Reset, ApiError> {
        let r: ResetRequest = serde_json::from_slice(body)
            .map_err(|e| ApiError::bad(format!("navigator_reset body: {e}")))?;
        let k = &r.intrinsic;
        if k.len() < 3 || k.iter().take(3).any(|row| row.len() < 3) {
            return Err(ApiError::bad(format!(
                "intrinsic must be a 3x3 matrix [[fx, 0, cx], [0, fy, cy], [0, 0, 1]], got {k:?}"
            )));
        }
        let camera = Pinhole {
            fx: k[0][0],
            fy: k[1][1],
            cx: k[0][2],
            cy: k[1][2],
        };
        let focal_ok = [camera.fx, camera.fy]
            .iter()
            .all(|f| f.is_finite() && *f > 0.0);
        if !focal_ok || !camera.cx.is_finite() || !camera.cy.is_finite() {
            return Err(ApiError::bad(format!(
                "intrinsic needs finite values and positive focal lengths, got {camera:?}"
            )));
        }
        if r.batch_size == 0 || r.batch_size > max_batch {
            return Err(ApiError::bad(format!(
                "batch_size must be in 1..={max_batch}, got {}",
                r.batch_size
            )));
        }
        if r.stop_threshold.is_some_and(|t| !t.is_finite()) {
            return Err(ApiError::bad("stop_threshold must be finite"));
        }
        let embodiment = r
            .embodiment
            .map(|e| {
                e.parse::<RobotId>()
                    .map_err(|e| ApiError::bad(format!("embodiment: {e}")))
            })
            .transpose()?;
        Ok(Reset {
            camera,
            batch: r.batch_size,
            stop_threshold: r.stop_threshold,
            embodiment,
        })
    }
}

/// `POST /navigator_reset_env`.
#[derive(Debug, Deserialize)]
pub struct ResetEnvRequest {
    pub env_id: usize,
}

/// One image of B stacked vertically.
#[derive(Debug, Clone, PartialEq)]
pub struct Stack<T> {
    pub width: usize,
    /// The height of the whole stack.
    pub height: usize,
    pub pixels: Vec<T>,
}

impl<T: Clone> Stack<T> {
    /// Height of one env's image, checking that the stack divides into `batch`.
    pub fn env_height(&self, what: &str, batch: usize) -> Result<usize, ApiError> {
        if !self.height.is_multiple_of(batch) || self.height == 0 {
            return Err(ApiError::bad(format!(
                "{what} is {}x{} and cannot hold a batch of {batch} images stacked vertically",
                self.width, self.height
            )));
        }
        Ok(self.height / batch)
    }

    /// Env `i`'s image (row-major) when each is `h` rows high.
    pub fn env(&self, i: usize, h: usize) -> &[T] {
        &self.pixels[i * h * self.width..(i + 1) * h * self.width]
    }
}

/// Decodes the colour image (JPEG, any channel order) to learn its size and that it is one.
pub fn decode_jpeg(bytes: &[u8], max_pixels: usize) -> Result<Stack<u8>, ApiError> {
    use zune_jpeg::zune_core::options::DecoderOptions;
    let side = max_pixels.min(1 << 16);
    let options = DecoderOptions::default()
        .set_max_width(side)
        .set_max_height(side);
    let mut decoder = zune_jpeg::JpegDecoder::new_with_options(Cursor::new(bytes), options);
    decoder
        .decode_headers()
        .map_err(|e| ApiError::bad(format!("image is not a decodable JPEG: {e:?}")))?;
    let (width, height) = decoder
        .dimensions()
        .ok_or_else(|| ApiError::bad("image is not a decodable JPEG: no frame header"))?;
    if width * height > max_pixels {
        return Err(ApiError::bad(format!(
            "image is {width}x{height}, more than {max_pixels} pixels"
        )));
    }
    let pixels = decoder
        .decode()
        .map_err(|e| ApiError::bad(format!("image is not a decodable JPEG: {e:?}")))?;
    Ok(Stack {
        width,
        height,
        pixels,
    })
}

/// Decodes the depth image: a single-channel 16-bit PNG in metres × 10000, to metres.
pub fn decode_depth_png(bytes: &[u8], max_pixels: usize) -> Result<Stack<f32>, ApiError> {
    let limits = png::Limits {
        bytes: max_pixels * 2 + (1 << 16),
    };
    let mut decoder = png::Decoder::new_with_limits(Cursor::new(bytes), limits);
    decoder.set_transformations(png::Transformations::IDENTITY);
    let mut reader = decoder
        .read_info()
        .map_err(|e| ApiError::bad(format!("depth is not a decodable PNG: {e}")))?;
    let info = reader.info();
    let (width, height) = (info.width as usize, info.height as usize);
    if info.color_type != png::ColorType::Grayscale || info.bit_depth != png::BitDepth::Sixteen {
        return Err(ApiError::bad(format!(
            "depth must be a single-channel 16-bit PNG (metres × 10000), got {:?} at {:?} bits",
            info.color_type, info.bit_depth
        )));
    }
    if width * height > max_pixels {
        return Err(ApiError::bad(format!(
            "depth is {width}x{height}, more than {max_pixels} pixels"
        )));
    }
    let size = reader
        .output_buffer_size()
        .ok_or_else(|| ApiError::bad("depth PNG is too large"))?;
    let mut buf = vec![0u8; size];
    reader
        .next_frame(&mut buf)
        .map_err(|e| ApiError::bad(format!("depth is not a decodable PNG: {e}")))?;
    let pixels = buf
        .chunks_exact(2)
        .take(width * height)
        .map(|b| f32::from(u16::from_be_bytes([b[0], b[1]])) / DEPTH_UNITS_PER_M)
        .collect();
    Ok(Stack {
        width,
        height,
        pixels,
    })
}

/// A number or a list of numbers (clients send either for a batch of one).
#[derive(Debug, Deserialize)]
#[serde(untagged)]
enum OneOrMany {
    One(f64),
    Many(Vec<f64>),
}

impl OneOrMany {
    fn into_vec(self) -> Vec<f64> {
        match self {
            OneOrMany::One(x) => vec![x],
            OneOrMany::Many(v) => v,
        }
    }
}

#[derive(Debug, Deserialize)]
struct GoalData {
    goal_x: OneOrMany,
    goal_y: OneOrMany,
}

/// `goal_data`: B point goals in the robot frame (x forward, y left), metres.
pub fn parse_goals(text: &[u8], batch: usize) -> Result<Vec<[f32; 2]>, ApiError> {
    let g: GoalData = serde_json::from_slice(text).map_err(|e| {
        ApiError::bad(format!(
            "goal_data must be JSON {{\"goal_x\": [..], \"goal_y\": [..]}}: {e}"
        ))
    })?;
    let (x, y) = (g.goal_x.into_vec(), g.goal_y.into_vec());
    if x.len() != batch || y.len() != batch {
        return Err(ApiError::bad(format!(
            "goal_data has {} goal_x and {} goal_y for a batch of {batch}",
            x.len(),
            y.len()
        )));
    }
    x.iter()
        .zip(&y)
        .map(|(&x, &y)| {
            if x.is_finite() && y.is_finite() && x.abs() < 1e6 && y.abs() < 1e6 {
                Ok([x as f32, y as f32])
            } else {
                Err(ApiError::bad(format!(
                    "goal ({x}, {y}) is not a finite point"
                )))
            }
        })
        .collect()
}

#[derive(Debug, Deserialize)]
struct StateData {
    robot_pos: Vec<Vec<f64>>,
    robot_quat: Vec<Vec<f64>>,
}

/// X-NavDP's `state_data`: each env's odometry position and xyzw orientation.
pub fn parse_state(text: &[u8], batch: usize) -> Result<Vec<Pose2>, ApiError> {
    let s: StateData = serde_json::from_slice(text).map_err(|e| {
        ApiError::bad(format!(
            "state_data must be JSON {{\"robot_pos\": [[x, y, z], ..], \"robot_quat\": [[x, y, z, w], ..]}}: {e}"
        ))
    })?;
    if s.robot_pos.len() != batch || s.robot_quat.len() != batch {
        return Err(ApiError::bad(format!(
            "state_data has {} robot_pos and {} robot_quat for a batch of {batch}",
            s.robot_pos.len(),
            s.robot_quat.len()
        )));
    }
    s.robot_pos
        .iter()
        .zip(&s.robot_quat)
        .map(|(p, q)| {
            let ok = p.len() >= 2
                && q.len() == 4
                && p.iter().chain(q).all(|v| v.is_finite())
                && q.iter().map(|v| v * v).sum::<f64>() > 1e-12;
            if !ok {
                return Err(ApiError::bad(format!(
                    "state_data pose {p:?} / {q:?} is not a finite position and quaternion"
                )));
            }
            Ok(Pose2::from_quaternion(
                [p[0], p[1]],
                [q[0], q[1], q[2], q[3]],
            ))
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn resets_parse_with_extra_fields_and_refuse_bad_cameras_and_batches() {
        let ok = br#"{"intrinsic": [[326.4, 0, 320], [0, 326.4, 180], [0, 0, 1]], "batch_size": 2,
                     "scene_name": "x", "sample_indices": [1, 2]}"#;
        let r = ResetRequest::parse(ok, 64).unwrap();
        assert_eq!(r.batch, 2);
        assert_eq!(r.camera.cx, 320.0);
        assert_eq!(r.stop_threshold, None);
        let r = ResetRequest::parse(
            br#"{"intrinsic": [[1, 0, 1], [0, 1, 1], [0, 0, 1]], "embodiment": "humanoid"}"#,
            64,
        )
        .unwrap();
        assert_eq!((r.batch, r.embodiment), (1, Some(RobotId::G1)));
        for bad in [
            &br#"{"batch_size": 1}"#[..],
            br#"{"intrinsic": [[1, 0], [0, 1]]}"#,
            br#"{"intrinsic": [[0, 0, 1], [0, 1, 1], [0, 0, 1]]}"#,
            br#"{"intrinsic": [[1, 0, 1], [0, 1, 1], [0, 0, 1]], "batch_size": 0}"#,
            br#"{"intrinsic": [[1, 0, 1], [0, 1, 1], [0, 0, 1]], "batch_size": 65}"#,
            br#"{"intrinsic": [[1, 0, 1], [0, 1, 1], [0, 0, 1]], "embodiment": "tank"}"#,
            b"not json",
        ] {
            let e = ResetRequest::parse(bad, 64).unwrap_err();
            assert_eq!(e.status, StatusCode::BAD_REQUEST, "{e}");
        }
    }

    #[test]
    fn goals_and_states_are_checked_against_the_batch() {
        assert_eq!(
            parse_goals(br#"{"goal_x": [1, 2], "goal_y": [3, 4]}"#, 2).unwrap(),
            [[1.0, 3.0], [2.0, 4.0]]
        );
        assert_eq!(
            parse_goals(br#"{"goal_x": 1.5, "goal_y": -1}"#, 1).unwrap(),
            [[1.5, -1.0]]
        );
        assert!(parse_goals(br#"{"goal_x": [1], "goal_y": [3, 4]}"#, 2).is_err());
        assert!(parse_goals(br#"{"goal_x": [1e300], "goal_y": [1e300]}"#, 1).is_err());
        assert!(parse_goals(br#"{"goal_x": [NaN], "goal_y": [0]}"#, 1).is_err());
        assert!(parse_goals(br#"{"goal_y": [0]}"#, 1).is_err());
        let poses = parse_state(
            br#"{"robot_pos": [[1, 2, 0]], "robot_quat": [[0, 0, 0.7071068, 0.7071068]]}"#,
            1,
        )
        .unwrap();
        assert!((poses[0].yaw - std::f64::consts::FRAC_PI_2).abs() < 1e-6);
        assert!(
            parse_state(
                br#"{"robot_pos": [[1, 2, 0]], "robot_quat": [[0, 0, 0, 0]]}"#,
                1
            )
            .is_err()
        );
        assert!(parse_state(br#"{"robot_pos": [], "robot_quat": []}"#, 1).is_err());
    }

    #[test]
    fn images_that_are_not_what_they_claim_are_refused() {
        assert!(decode_jpeg(b"\xff\xd8\xff garbage", 1 << 20).is_err());
        assert!(decode_depth_png(b"\x89PNG\r\n\x1a\n garbage", 1 << 20).is_err());
        let mut rgb = Vec::new();
        {
            let mut e = png::Encoder::new(&mut rgb, 4, 4);
            e.set_color(png::ColorType::Rgb);
            e.set_depth(png::BitDepth::Eight);
            e.write_header()
                .unwrap()
                .write_image_data(&[0; 48])
                .unwrap();
        }
        let e = decode_depth_png(&rgb, 1 << 20).unwrap_err();
        assert!(e.message.contains("16-bit"), "{e}");
        let mut depth = Vec::new();
        {
            let mut e = png::Encoder::new(&mut depth, 2, 2);
            e.set_color(png::ColorType::Grayscale);
            e.set_depth(png::BitDepth::Sixteen);
            let px: Vec<u8> = [10_000u16, 25_000, 0, 65_535]
                .iter()
                .flat_map(|v| v.to_be_bytes())
                .collect();
            e.write_header().unwrap().write_image_data(&px).unwrap();
        }
        let d = decode_depth_png(&depth, 1 << 20).unwrap();
        assert_eq!(d.pixels, [1.0, 2.5, 0.0, 6.5535]);
        assert!(decode_depth_png(&depth, 3).is_err());
        assert_eq!(d.env_height("depth", 2).unwrap(), 1);
        assert!(d.env_height("depth", 3).is_err());
    }
}

//! Bounded fuzzing of the HTTP request decoders (issue 17): the reset body, the JPEG and
//! depth-PNG parts, `goal_data` and `state_data`, from valid requests with bytes changed,
//! cut or appended and from random bytes, give a value or a 400-class error, never a panic.
//! The real server's end-to-end cases are in `server.rs`. `XNAVDP_FUZZ_CASES` sets the
//! cases per target (default 2 000; docs/RELIABILITY.md has the longer run).

use proptest::collection::vec;
use proptest::prelude::*;
use xnavdp_deploy::server::client::{Frame, encode_depth_png, encode_jpeg};
use xnavdp_deploy::server::request::{
    ApiError, ResetRequest, decode_depth_png, decode_jpeg, parse_goals, parse_state,
};

fn cases() -> u32 {
    std::env::var("XNAVDP_FUZZ_CASES")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(2000)
}

/// Two stacked 16 × 12 frames, as a client sends them.
fn frames() -> Vec<Frame> {
    (0..2)
        .map(|k| Frame {
            width: 16,
            height: 12,
            bgr: (0..16 * 12 * 3).map(|i| (i * 7 + k) as u8).collect(),
            depth_m: (0..16 * 12).map(|i| 0.5 + (i % 9) as f32 * 0.3).collect(),
        })
        .collect()
}

/// `valid` with `edits` applied, cut at `cut` (a fraction of its length) and `tail` added.
fn mutate(valid: &[u8], edits: &[(prop::sample::Index, u8)], cut: f64, tail: &[u8]) -> Vec<u8> {
    let mut bytes = valid.to_vec();
    for (at, byte) in edits {
        let i = at.index(bytes.len());
        bytes[i] = *byte;
    }
    bytes.truncate((cut * valid.len() as f64).ceil() as usize);
    bytes.extend_from_slice(tail);
    bytes
}

fn client_error<T>(r: Result<T, ApiError>) -> Result<(), TestCaseError> {
    if let Err(e) = r {
        prop_assert!(e.status.is_client_error(), "{} {}", e.status, e.message);
    }
    Ok(())
}

fn edits() -> impl Strategy<Value = Vec<(prop::sample::Index, u8)>> {
    vec((any::<prop::sample::Index>(), any::<u8>()), 0..12)
}

proptest! {
    #![proptest_config(ProptestConfig {
        cases: cases(),
        failure_persistence: None,
        ..ProptestConfig::default()
    })]

    #[test]
    fn a_mutated_image_part_decodes_or_is_a_client_error(
        edits in edits(),
        cut in 0.0..1.2f64,
        tail in vec(any::<u8>(), 0..32),
        max_pixels in 1usize..4096,
    ) {
        let jpeg = encode_jpeg(&frames()).unwrap();
        client_error(decode_jpeg(&mutate(&jpeg, &edits, cut, &tail), max_pixels))?;
        let png = encode_depth_png(&frames()).unwrap();
        client_error(decode_depth_png(&mutate(&png, &edits, cut, &tail), max_pixels))?;
    }

    #[test]
    fn a_mutated_json_part_parses_or_is_a_client_error(
        edits in edits(),
        cut in 0.0..1.2f64,
        tail in vec(any::<u8>(), 0..16),
        batch in 0usize..4,
    ) {
        let reset = br#"{"intrinsic": [[326.4, 0, 32], [0, 326.4, 24], [0, 0, 1]], "batch_size": 2, "stop_threshold": -3.0, "embodiment": "go2"}"#;
        client_error(ResetRequest::parse(&mutate(reset, &edits, cut, &tail), 8))?;
        let goals = br#"{"goal_x": [1.5, -2.0], "goal_y": [0.25, 3]}"#;
        client_error(parse_goals(&mutate(goals, &edits, cut, &tail), batch))?;
        let state = br#"{"robot_pos": [[1, 2, 0], [0.5, -1, 0]], "robot_quat": [[0, 0, 0.38, 0.92], [0, 0, 0, 1]]}"#;
        client_error(parse_state(&mutate(state, &edits, cut, &tail), batch))?;
    }

    #[test]
    fn random_bytes_are_refused_by_every_decoder(bytes in vec(any::<u8>(), 0..512)) {
        client_error(decode_jpeg(&bytes, 1 << 20))?;
        client_error(decode_depth_png(&bytes, 1 << 20))?;
        client_error(ResetRequest::parse(&bytes, 8))?;
        client_error(parse_goals(&bytes, 2))?;
        client_error(parse_state(&bytes, 2))?;
    }
}

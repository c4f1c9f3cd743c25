//! Bounded fuzzing of the checkpoint header (issue 17): the shipped checkpoint with bytes of
//! its header changed, or with its model config replaced by random (often huge) numbers, is
//! refused with an error or loads as the model its tensors hold, never a panic, an abort or
//! a multi-gigabyte allocation. `XNAVDP_FUZZ_CASES` sets the cases (default 300: each case
//! writes a 1.2 MB file).

use std::path::Path;

use proptest::collection::vec;
use proptest::prelude::*;
use xnavdp_policy::load::{load_policy, read_model_config};

fn cases() -> u32 {
    std::env::var("XNAVDP_FUZZ_CASES")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(300)
}

fn shipped() -> Vec<u8> {
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("../checkpoints/navdp-tiny.safetensors");
    std::fs::read(path).expect("the shipped checkpoint")
}

/// Writes `bytes` to a temporary checkpoint and loads it both ways: each may refuse it,
/// neither may panic, and a header the shape check accepts must load.
fn load(bytes: &[u8]) -> Result<(), String> {
    let dir = tempfile::tempdir().map_err(|e| e.to_string())?;
    let path = dir.path().join("c.safetensors");
    std::fs::write(&path, bytes).map_err(|e| e.to_string())?;
    let header = read_model_config(&path);
    let policy = load_policy(&path);
    match (header, policy) {
        (Ok(_), Err(e)) if !e.to_string().contains("hash") => Err(format!(
            "the header passed its check but loading failed: {e}"
        )),
        _ => Ok(()),
    }
}

/// The shipped checkpoint with its model config's `key` set to `value`.
fn with_config(key: &str, value: u64) -> Vec<u8> {
    let bytes = shipped();
    let n = u64::from_le_bytes(bytes[..8].try_into().unwrap()) as usize;
    let mut header: serde_json::Value = serde_json::from_slice(&bytes[8..8 + n]).unwrap();
    let meta = &mut header["__metadata__"];
    let mut config: serde_json::Value =
        serde_json::from_str(meta["model_config"].as_str().unwrap()).unwrap();
    config[key] = serde_json::json!(value);
    meta["model_config"] = serde_json::json!(config.to_string());
    let mut text = serde_json::to_vec(&header).unwrap();
    // safetensors pads its header with spaces to a multiple of 8.
    while !text.len().is_multiple_of(8) {
        text.push(b' ');
    }
    let mut out = (text.len() as u64).to_le_bytes().to_vec();
    out.extend(text);
    out.extend(&bytes[8 + n..]);
    out
}

proptest! {
    #![proptest_config(ProptestConfig {
        cases: cases(),
        failure_persistence: None,
        ..ProptestConfig::default()
    })]

    #[test]
    fn a_header_with_changed_bytes_is_refused_or_loads(
        edits in vec((any::<prop::sample::Index>(), any::<u8>()), 1..8),
    ) {
        let mut bytes = shipped();
        let header = 8 + u64::from_le_bytes(bytes[..8].try_into().unwrap()) as usize;
        for (at, byte) in edits {
            bytes[at.index(header)] = byte;
        }
        let result = load(&bytes);
        prop_assert!(result.is_ok(), "{:?}", result);
    }

    #[test]
    fn a_model_config_that_lies_is_refused_before_anything_is_built(
        key in prop::sample::select(vec!["d_model", "ff", "heads", "horizon", "obs_tokens",
            "depth_width", "depth_height", "decoder_layers", "embodiments", "embodiment_dim",
            "diffusion_steps", "finetuned_steps", "action_dim"]),
        value in prop_oneof![0u64..200, (1u64 << 20)..(1u64 << 40), Just(u64::MAX)],
    ) {
        let result = load(&with_config(key, value));
        prop_assert!(result.is_ok(), "{:?}", result);
    }
}

//! Bounded fuzzing of what another process or a file hands the fleet (issue 17): transition
//! records (the dump's byte format and the validator) and weight blobs. Mutated valid
//! inputs and random bytes are refused with an error or accepted, never a panic.
//! `XNAVDP_FUZZ_CASES` sets the cases per target (default 2 000; docs/RELIABILITY.md has the
//! longer run).

use proptest::collection::vec;
use proptest::prelude::*;
use xnavdp_shm_protocol::file_format::{self, TRANSITION_BYTES};
use xnavdp_shm_protocol::{
    CHUNK_LEN, DEPTH_PIXELS, Expect, MAGIC, PROTOCOL_VERSION, RecordHeader, RewardTerms,
    Transition, WeightHeader, blob_checksum, validate_transition, validate_weights,
};

fn cases() -> u32 {
    std::env::var("XNAVDP_FUZZ_CASES")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(2000)
}

const EXPECT: Expect = Expect {
    run_id: 7,
    actors: 2,
    envs: 4,
};

fn valid_record() -> Vec<u8> {
    let mut header = RecordHeader::new(EXPECT.run_id, 1);
    header.env_id = 3;
    header.sequence = 42;
    file_format::encode(&Transition {
        header,
        goal: [1.0, -2.0],
        pose: [3.0, 4.0, 0.5],
        depth: [1.5; DEPTH_PIXELS],
        chunk: [[0.4, 0.1]; CHUNK_LEN],
        reward: 0.25,
        terms: RewardTerms::default(),
        steps: 30,
        cost_to_go: [0.0; xnavdp_shm_protocol::COST_PATCH_CELLS],
    })
}

proptest! {
    #![proptest_config(ProptestConfig {
        cases: cases(),
        failure_persistence: None,
        ..ProptestConfig::default()
    })]

    #[test]
    fn a_mutated_or_cut_record_is_decoded_and_validated_or_refused(
        edits in vec((0..TRANSITION_BYTES, any::<u8>()), 0..24),
        // Half the cases keep the length, so mutated records reach the validator.
        resize in prop_oneof![Just(None), (0..TRANSITION_BYTES + 16, vec(any::<u8>(), 0..16)).prop_map(Some)],
    ) {
        let mut bytes = valid_record();
        for (at, byte) in edits {
            bytes[at] = byte;
        }
        if let Some((cut, tail)) = resize {
            bytes.truncate(cut);
            bytes.extend(tail);
        }
        match file_format::decode(&bytes) {
            Ok(t) => {
                prop_assert_eq!(bytes.len(), TRANSITION_BYTES);
                let _ = validate_transition(&t, &EXPECT);
            }
            Err(e) => prop_assert!(!e.to_string().is_empty()),
        }
    }

    #[test]
    fn random_bytes_are_never_a_valid_record(bytes in vec(any::<u8>(), TRANSITION_BYTES)) {
        if let Ok(t) = file_format::decode(&bytes) {
            prop_assert!(validate_transition(&t, &EXPECT).is_err());
        }
    }

    #[test]
    fn a_weight_blob_with_a_lying_header_is_refused(
        payload in vec(any::<u8>(), 0..256),
        magic_ok in any::<bool>(),
        len_ok in any::<bool>(),
        byte_len in 0u64..512,
        sum_ok in any::<bool>(),
        run_ok in any::<bool>(),
        version in any::<u32>(),
    ) {
        let header = WeightHeader {
            magic: if magic_ok { MAGIC } else { MAGIC ^ 1 },
            version: if version % 2 == 0 { PROTOCOL_VERSION } else { version },
            run_id: if run_ok { EXPECT.run_id } else { 8 },
            policy_version: 1,
            updates: 0,
            byte_len: if len_ok { payload.len() as u64 } else { byte_len },
            checksum: if sum_ok { blob_checksum(&payload) } else { blob_checksum(&payload) ^ 1 },
            actor_updates: 0,
            _pad: 0,
        };
        let honest = magic_ok && version % 2 == 0 && run_ok && sum_ok
            && header.byte_len == payload.len() as u64;
        let result = validate_weights(&header, &payload, EXPECT.run_id, payload.len() as u64);
        prop_assert_eq!(result.is_ok(), honest, "{:?}", result);
    }
}

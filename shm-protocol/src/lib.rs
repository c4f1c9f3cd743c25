//! Shared-memory message layouts between the actors and the learner (docs/ARCHITECTURE.md,
//! "Processes and data flow"): `#[repr(C)]` records that actors write in place into loaned iceoryx2
//! memory, the service names of a run, the service limits of a fleet, and the validation of every
//! record a process receives.
//!
//! | service                      | payload                         | direction        |
//! |------------------------------|---------------------------------|------------------|
//! | `xnavdp/{run}/transitions`   | [`Transition`]                  | actors → learner |
//! | `xnavdp/{run}/weights`       | `[u8]` with a [`WeightHeader`]  | learner → actors |
//! | `xnavdp/{run}/control`       | [`Control`]                     | learner → actors |
//! | `xnavdp/{run}/heartbeat`     | [`Heartbeat`]                   | actors → learner |
//!
//! Every record starts with [`MAGIC`] and [`PROTOCOL_VERSION`]; a process drops (and counts)
//! whatever does not validate, it never trusts another process's bytes.

use iceoryx2::prelude::ZeroCopySend;

pub mod services;
pub mod wire;

/// "XNAV", little endian: the first four bytes of every record.
pub const MAGIC: u32 = u32::from_le_bytes(*b"XNAV");
/// Bumped on every layout change.
pub const PROTOCOL_VERSION: u32 = 3;
/// Depth image of a transition (the policy's default camera).
pub const DEPTH_WIDTH: usize = 64;
pub const DEPTH_HEIGHT: usize = 48;
pub const DEPTH_PIXELS: usize = DEPTH_WIDTH * DEPTH_HEIGHT;
/// Waypoints of an executed chunk (docs/METHOD.md §1).
pub const CHUNK_LEN: usize = 24;
/// Cells of the privileged cost-to-go patch a transition carries (17 x 17, the layout of
/// `xnavdp_policy::cost_to_go`; zeros when the run's critic does not read it).
pub const COST_PATCH_CELLS: usize = 17 * 17;
/// Largest magnitude of a patch cell (metres, the patch's clip).
pub const COST_PATCH_LIMIT: f32 = 3.0;
/// Largest finite reward a record may carry (the macro reward is clipped to ±100).
pub const REWARD_LIMIT: f32 = 100.0;

/// Transition flags.
pub mod flags {
    /// The episode ended here, by any cause.
    pub const TERMINAL: u32 = 1;
    /// It ended by time-out (bootstrap through it, docs/METHOD.md §2, Departures).
    pub const TRUNCATED: u32 = 2;
    /// From an evaluation episode (best unperturbed candidate).
    pub const EVAL: u32 = 4;
    /// The episode succeeded (only with TERMINAL).
    pub const SUCCESS: u32 = 8;
    /// Not a transition: the observation at a time-out, sent right after the TRUNCATED
    /// record so the learner can bootstrap through it (protocol version 2). Its chunk and
    /// reward are zero and it is never sampled itself.
    pub const FINAL: u32 = 16;
    /// Every defined bit.
    pub const ALL: u32 = TERMINAL | TRUNCATED | EVAL | SUCCESS | FINAL;
}

/// A restarted actor (a new incarnation of the same actor id) numbers its records from
/// `incarnation << INCARNATION_SHIFT`, so they never repeat an earlier incarnation's.
pub const INCARNATION_SHIFT: u32 = 40;

/// The first sequence number of an incarnation.
pub fn first_sequence(incarnation: u64) -> u64 {
    incarnation << INCARNATION_SHIFT
}

/// The incarnation that sent the record with this sequence number.
pub fn incarnation_of(sequence: u64) -> u64 {
    sequence >> INCARNATION_SHIFT
}

/// What every record starts with.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Eq, ZeroCopySend)]
#[type_name("xnavdp::RecordHeader")]
pub struct RecordHeader {
    pub magic: u32,
    pub version: u32,
    /// The run's id: records of another run are foreign.
    pub run_id: u64,
    pub actor_id: u32,
    pub env_id: u32,
    /// Per actor, strictly increasing over everything it sends, from
    /// [`first_sequence`] of its incarnation.
    pub sequence: u64,
    /// The weight version that chose the chunk (0 = the pretrained checkpoint).
    pub policy_version: u64,
    /// 0 Dingo, 1 Go2, 2 G1.
    pub embodiment: u32,
    pub flags: u32,
    /// The actor's vectorised steps so far (its clock).
    pub actor_steps: u64,
}

impl RecordHeader {
    pub fn new(run_id: u64, actor_id: u32) -> RecordHeader {
        RecordHeader {
            magic: MAGIC,
            version: PROTOCOL_VERSION,
            run_id,
            actor_id,
            env_id: 0,
            sequence: 0,
            policy_version: 0,
            embodiment: 0,
            flags: 0,
            actor_steps: 0,
        }
    }
}

/// The macro reward's terms (docs/METHOD.md §5), each summed over the macro step before scaling.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Default, ZeroCopySend)]
#[type_name("xnavdp::RewardTerms")]
pub struct RewardTerms {
    pub living: f32,
    pub arrival: f32,
    pub collision: f32,
    pub immobility: f32,
    pub stability: f32,
    pub progress: f32,
}

impl RewardTerms {
    fn values(&self) -> [f32; 6] {
        [
            self.living,
            self.arrival,
            self.collision,
            self.immobility,
            self.stability,
            self.progress,
        ]
    }
}

/// One macro step of one env: the observation before planning, the executed chunk and the
/// macro reward (docs/METHOD.md §2). The next observation is the next record of the same env.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend)]
#[type_name("xnavdp::Transition")]
pub struct Transition {
    pub header: RecordHeader,
    /// The goal in the robot frame (m).
    pub goal: [f32; 2],
    /// The robot's planar pose (x, y in m, yaw in rad) in the scene when it planned: not an
    /// input of the policy, it places the record in replay viewers.
    pub pose: [f32; 3],
    /// Planar depth (m), row-major, 0 = no reading.
    pub depth: [f32; DEPTH_PIXELS],
    /// The executed chunk in the policy's network units (scaled per-step deltas).
    pub chunk: [[f32; 2]; CHUNK_LEN],
    /// R (docs/METHOD.md §2).
    pub reward: f32,
    pub terms: RewardTerms,
    /// Control steps executed (L).
    pub steps: u32,
    /// The oracle's cost-to-go around the robot when it planned (training critics only,
    /// docs/METHOD.md §3, "Privileged input"); zeros when the run does not use it.
    pub cost_to_go: [f32; COST_PATCH_CELLS],
}

/// Little-endian field-by-field encoding of a [`Transition`] for files (replay dumps):
/// independent of the in-memory layout, and decoding checks the length.
pub mod file_format {
    use super::*;
    use crate::wire::{Reader, put_header, read_header};

    /// Encoded size of one transition.
    pub const TRANSITION_BYTES: usize = crate::wire::HEADER_BYTES
        + 4 * (2 + 3 + DEPTH_PIXELS + 2 * CHUNK_LEN + 1 + 6 + 1 + COST_PATCH_CELLS);

    pub fn encode(t: &Transition) -> Vec<u8> {
        let mut out = Vec::with_capacity(TRANSITION_BYTES);
        put_header(&mut out, &t.header);
        let terms = t.terms.values();
        let floats = t
            .goal
            .iter()
            .chain(&t.pose)
            .chain(&t.depth)
            .chain(t.chunk.iter().flatten())
            .chain(std::iter::once(&t.reward))
            .chain(&terms);
        for v in floats {
            out.extend(v.to_le_bytes());
        }
        out.extend(t.steps.to_le_bytes());
        for v in &t.cost_to_go {
            out.extend(v.to_le_bytes());
        }
        out
    }

    /// Decodes [`encode`]'s bytes; the caller validates the values.
    pub fn decode(bytes: &[u8]) -> Result<Transition, RecordError> {
        if bytes.len() != TRANSITION_BYTES {
            return Err(RecordError::Length {
                found: bytes.len() as u64,
                expected: TRANSITION_BYTES as u64,
            });
        }
        let mut r = Reader::new(bytes);
        let header = read_header(&mut r);
        let mut f = || f32::from_bits(r.u32());
        let goal = [f(), f()];
        let pose = [f(), f(), f()];
        let mut depth = [0f32; DEPTH_PIXELS];
        depth.iter_mut().for_each(|d| *d = f());
        let mut chunk = [[0f32; 2]; CHUNK_LEN];
        chunk.iter_mut().flatten().for_each(|d| *d = f());
        let reward = f();
        let terms = RewardTerms {
            living: f(),
            arrival: f(),
            collision: f(),
            immobility: f(),
            stability: f(),
            progress: f(),
        };
        let steps = r.u32();
        let mut cost_to_go = [0f32; COST_PATCH_CELLS];
        cost_to_go
            .iter_mut()
            .for_each(|v| *v = f32::from_bits(r.u32()));
        Ok(Transition {
            header,
            goal,
            pose,
            depth,
            chunk,
            reward,
            terms,
            steps,
            cost_to_go,
        })
    }
}

/// The user header of a weight blob; the payload is the tensors' f32 little-endian bytes in
/// the order both sides derive from the model config.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, ZeroCopySend)]
#[type_name("xnavdp::WeightHeader")]
pub struct WeightHeader {
    pub magic: u32,
    pub version: u32,
    pub run_id: u64,
    /// Strictly increasing per run; 1 is the first update.
    pub policy_version: u64,
    /// Learner updates so far.
    pub updates: u64,
    pub byte_len: u64,
    /// [`checksum`] of the payload.
    pub checksum: u64,
    /// Actor updates so far (saturating; 0 during the critic-only warm-up).
    pub actor_updates: u32,
    pub _pad: u32,
}

impl WeightHeader {
    /// The header of `blob` as version `policy_version` after `updates` updates (its length
    /// and checksum taken here; the learner takes the checksum as it writes the blob).
    pub fn of_blob(run_id: u64, policy_version: u64, updates: u64, blob: &[u8]) -> WeightHeader {
        WeightHeader {
            magic: MAGIC,
            version: PROTOCOL_VERSION,
            run_id,
            policy_version,
            updates,
            byte_len: blob.len() as u64,
            checksum: blob_checksum(blob),
            actor_updates: 0,
            _pad: 0,
        }
    }
}

/// What the learner or launcher tells the actors.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Eq, ZeroCopySend)]
#[type_name("xnavdp::Control")]
pub struct Control {
    pub magic: u32,
    pub version: u32,
    pub run_id: u64,
    /// One of the `CONTROL_*` kinds.
    pub kind: u32,
    pub _pad: u32,
}

/// Stop sending, flush, exit 0.
pub const CONTROL_SHUTDOWN: u32 = 1;

impl Control {
    pub fn new(run_id: u64, kind: u32) -> Control {
        Control {
            magic: MAGIC,
            version: PROTOCOL_VERSION,
            run_id,
            kind,
            _pad: 0,
        }
    }
}

/// An actor's periodic sign of life with its counters.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Eq, ZeroCopySend)]
#[type_name("xnavdp::Heartbeat")]
pub struct Heartbeat {
    pub header: RecordHeader,
    /// Simulator control steps of all its envs so far.
    pub env_steps: u64,
    pub episodes: u64,
    pub successes: u64,
    /// Evaluation episodes finished and their successes.
    pub eval_episodes: u64,
    pub eval_successes: u64,
    /// 1 on the actor's last heartbeat: everything it sent precedes it, and
    /// `header.sequence` is one past its last transition.
    pub last: u32,
    pub _pad: u32,
}

/// Why a received record was rejected.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum RecordError {
    #[error("bad magic {0:#010x}")]
    Magic(u32),
    #[error("protocol version {found}, expected {PROTOCOL_VERSION}")]
    Version { found: u32 },
    #[error("record of run {found}, this is run {expected}")]
    ForeignRun { found: u64, expected: u64 },
    #[error("actor id {found} out of range (fleet of {actors})")]
    Actor { found: u32, actors: u32 },
    #[error("env id {found} out of range ({envs} envs per actor)")]
    Env { found: u32, envs: u32 },
    #[error("embodiment {0} out of range")]
    Embodiment(u32),
    #[error("unknown flag bits {0:#x}")]
    Flags(u32),
    #[error("a FINAL observation record carries transition flags {0:#x}")]
    FinalFlags(u32),
    #[error("non-finite or out-of-range number in {0}")]
    Number(&'static str),
    #[error("weight blob of {found} bytes, expected {expected}")]
    Length { found: u64, expected: u64 },
    #[error("weight blob checksum {found:#018x}, header says {expected:#018x}")]
    Checksum { found: u64, expected: u64 },
    #[error("{record} of {found} bytes, expected {expected}")]
    Size {
        record: &'static str,
        found: usize,
        expected: usize,
    },
}

/// What a receiver expects of the records of its run.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Expect {
    pub run_id: u64,
    pub actors: u32,
    pub envs: u32,
}

fn check_header(h: &RecordHeader, e: &Expect) -> Result<(), RecordError> {
    if h.magic != MAGIC {
        return Err(RecordError::Magic(h.magic));
    }
    if h.version != PROTOCOL_VERSION {
        return Err(RecordError::Version { found: h.version });
    }
    if h.run_id != e.run_id {
        return Err(RecordError::ForeignRun {
            found: h.run_id,
            expected: e.run_id,
        });
    }
    if h.actor_id >= e.actors {
        return Err(RecordError::Actor {
            found: h.actor_id,
            actors: e.actors,
        });
    }
    Ok(())
}

/// Checks everything a learner relies on: header, ids, flags, finite numbers in range.
pub fn validate_transition(t: &Transition, e: &Expect) -> Result<(), RecordError> {
    let h = &t.header;
    check_header(h, e)?;
    if h.env_id >= e.envs {
        return Err(RecordError::Env {
            found: h.env_id,
            envs: e.envs,
        });
    }
    if h.embodiment > 2 {
        return Err(RecordError::Embodiment(h.embodiment));
    }
    if h.flags & !flags::ALL != 0 {
        return Err(RecordError::Flags(h.flags & !flags::ALL));
    }
    let ends = flags::TERMINAL | flags::TRUNCATED | flags::SUCCESS;
    if h.flags & flags::FINAL != 0 && h.flags & ends != 0 {
        return Err(RecordError::FinalFlags(h.flags));
    }
    if !t.goal.iter().all(|v| v.is_finite()) {
        return Err(RecordError::Number("goal"));
    }
    if !t.pose.iter().all(|v| v.is_finite()) {
        return Err(RecordError::Number("pose"));
    }
    if !t.depth.iter().all(|v| v.is_finite() && *v >= 0.0) {
        return Err(RecordError::Number("depth"));
    }
    // Network units are clipped to [-1, 1] by the sampler.
    if !t
        .chunk
        .iter()
        .flatten()
        .all(|v| v.is_finite() && v.abs() <= 1.0 + 1e-4)
    {
        return Err(RecordError::Number("chunk"));
    }
    if !(t.reward.is_finite() && t.reward.abs() <= REWARD_LIMIT) {
        return Err(RecordError::Number("reward"));
    }
    if !t.terms.values().iter().all(|v| v.is_finite()) {
        return Err(RecordError::Number("reward terms"));
    }
    if !t
        .cost_to_go
        .iter()
        .all(|v| v.is_finite() && v.abs() <= COST_PATCH_LIMIT)
    {
        return Err(RecordError::Number("cost-to-go patch"));
    }
    Ok(())
}

/// Checks a heartbeat's header.
pub fn validate_heartbeat(b: &Heartbeat, e: &Expect) -> Result<(), RecordError> {
    check_header(&b.header, e)
}

/// Checks a weight blob against its header and the expected size.
pub fn validate_weights(
    h: &WeightHeader,
    payload: &[u8],
    run_id: u64,
    expected_len: u64,
) -> Result<(), RecordError> {
    if h.magic != MAGIC {
        return Err(RecordError::Magic(h.magic));
    }
    if h.version != PROTOCOL_VERSION {
        return Err(RecordError::Version { found: h.version });
    }
    if h.run_id != run_id {
        return Err(RecordError::ForeignRun {
            found: h.run_id,
            expected: run_id,
        });
    }
    let len = payload.len() as u64;
    if h.byte_len != expected_len || len != expected_len {
        return Err(RecordError::Length {
            found: len.min(h.byte_len),
            expected: expected_len,
        });
    }
    let found = blob_checksum(payload);
    if found != h.checksum {
        return Err(RecordError::Checksum {
            found,
            expected: h.checksum,
        });
    }
    Ok(())
}

/// The weight blob's checksum of `bytes`: [`BlobChecksum`] over its 4-byte little-endian
/// words, the 0–3 bytes left over into lane 0.
pub fn blob_checksum(bytes: &[u8]) -> u64 {
    let mut sum = BlobChecksum::new();
    let words = bytes.chunks_exact(4);
    let tail = words.remainder();
    for w in words {
        sum.word(u32::from_le_bytes([w[0], w[1], w[2], w[3]]));
    }
    for &b in tail {
        sum.lanes[0] = (sum.lanes[0] ^ u32::from(b)).wrapping_mul(BlobChecksum::PRIME);
    }
    sum.finish()
}

/// The weight blob's checksum, fed word by word or a whole f32 slice at a time (the
/// learner hashes each variable's values as it writes them, while they are in cache):
/// FNV-1a 32 in sixteen interleaved lanes (word i into lane i mod 16), the lanes folded in
/// order by FNV-1a 64. One FNV chain waits on each multiply (about 2.5 GB/s); sixteen
/// 32-bit lanes are one vector multiply per 64 bytes, so checking a blob costs less than
/// copying it (docs/BENCHMARKS.md, "Weight broadcast"). Each step is a bijection of a
/// lane's state, so blobs that differ in one word always differ in checksum. Not
/// cryptographic; [`checksum`] stays the replay files' checksum.
#[derive(Clone, Debug)]
pub struct BlobChecksum {
    lanes: [u32; 16],
    /// Words taken so far, mod 16: the lane of the next one.
    next: usize,
}

impl Default for BlobChecksum {
    fn default() -> Self {
        Self::new()
    }
}

impl BlobChecksum {
    const PRIME: u32 = 0x0100_0193;

    pub fn new() -> BlobChecksum {
        let mut lanes = [0u32; 16];
        for (i, lane) in lanes.iter_mut().enumerate() {
            *lane = 0x811c_9dc5 ^ i as u32;
        }
        BlobChecksum { lanes, next: 0 }
    }

    /// One 4-byte word of the blob.
    pub fn word(&mut self, w: u32) {
        self.lanes[self.next] = (self.lanes[self.next] ^ w).wrapping_mul(Self::PRIME);
        self.next = (self.next + 1) % 16;
    }

    /// The little-endian words of `values`, in order.
    pub fn f32s(&mut self, values: &[f32]) {
        // Up to the next lane 0 one word at a time, then whole rows of 16 lanes.
        let lead = ((16 - self.next) % 16).min(values.len());
        for v in &values[..lead] {
            self.word(v.to_bits());
        }
        let rest = &values[lead..];
        let rows = rest.len() / 16 * 16;
        rows_f32(&mut self.lanes, &rest[..rows]);
        for v in &rest[rows..] {
            self.word(v.to_bits());
        }
    }

    pub fn finish(&self) -> u64 {
        self.lanes.iter().fold(0xcbf2_9ce4_8422_2325, |h, &lane| {
            (h ^ u64::from(lane)).wrapping_mul(0x0000_0100_0000_01b3)
        })
    }
}

/// Whole rows of 16 words into the 16 lanes, with AVX2 where the CPU has it (the loop is
/// one vector multiply per row).
fn rows_f32(lanes: &mut [u32; 16], values: &[f32]) {
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx2") {
        // SAFETY: the CPU has AVX2, the one feature `rows_f32_avx2` is compiled for.
        return unsafe { rows_f32_avx2(lanes, values) };
    }
    rows_f32_lanes(lanes, values);
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
fn rows_f32_avx2(lanes: &mut [u32; 16], values: &[f32]) {
    rows_f32_lanes(lanes, values);
}

#[inline(always)]
fn rows_f32_lanes(lanes: &mut [u32; 16], values: &[f32]) {
    for row in values.chunks_exact(16) {
        for (lane, v) in lanes.iter_mut().zip(row) {
            *lane = (*lane ^ v.to_bits()).wrapping_mul(BlobChecksum::PRIME);
        }
    }
}

/// FNV-1a 64 over 8-byte words (then the tail bytes): detects torn or corrupted blobs at
/// memory speed; not cryptographic.
pub fn checksum(bytes: &[u8]) -> u64 {
    const PRIME: u64 = 0x0000_0100_0000_01b3;
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    let mut words = bytes.chunks_exact(8);
    for w in &mut words {
        let mut a = [0u8; 8];
        a.copy_from_slice(w);
        h = (h ^ u64::from_le_bytes(a)).wrapping_mul(PRIME);
    }
    for &b in words.remainder() {
        h = (h ^ u64::from(b)).wrapping_mul(PRIME);
    }
    h
}

/// The service names of one run: `xnavdp/{run_id:016x}/…`, so two runs never meet.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ServiceNames {
    pub transitions: String,
    pub weights: String,
    pub control: String,
    pub heartbeat: String,
}

impl ServiceNames {
    pub fn new(run_id: u64) -> ServiceNames {
        let base = format!("xnavdp/{run_id:016x}");
        ServiceNames {
            transitions: format!("{base}/transitions"),
            weights: format!("{base}/weights"),
            control: format!("{base}/control"),
            heartbeat: format!("{base}/heartbeat"),
        }
    }
}

/// Service limits derived from the fleet, not iceoryx2's defaults.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ServiceLimits {
    /// Every actor, a restarted one overlapping its dead predecessor, the learner, the
    /// launcher.
    pub max_nodes: usize,
    pub max_publishers: usize,
    pub max_subscribers: usize,
    /// Transitions a subscriber may hold unread.
    pub transition_buffer: usize,
}

impl ServiceLimits {
    pub fn for_fleet(actors: usize, envs_per_actor: usize, round_steps: usize) -> ServiceLimits {
        let ports = 2 * actors + 2;
        ServiceLimits {
            max_nodes: ports + 1,
            max_publishers: ports,
            max_subscribers: ports,
            // The learner drains continuously; a deep buffer would only cost shared memory
            // (every publisher preallocates buffer × subscribers samples).
            transition_buffer: (envs_per_actor * round_steps).clamp(64, 256),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn record() -> Transition {
        Transition {
            header: RecordHeader::new(7, 1),
            goal: [1.0, 2.0],
            pose: [3.0, 4.0, 0.5],
            depth: [1.5; DEPTH_PIXELS],
            chunk: [[0.5, -0.25]; CHUNK_LEN],
            reward: -1.0,
            terms: RewardTerms::default(),
            steps: 30,
            cost_to_go: [0.0; COST_PATCH_CELLS],
        }
    }

    const EXPECT: Expect = Expect {
        run_id: 7,
        actors: 2,
        envs: 4,
    };

    #[test]
    fn a_good_record_passes_and_each_defect_is_named() {
        validate_transition(&record(), &EXPECT).unwrap();
        let mut last = record();
        last.header.flags = flags::FINAL | flags::EVAL;
        validate_transition(&last, &EXPECT).unwrap();
        type Spoil = fn(&mut Transition);
        let cases: Vec<(Spoil, &str)> = vec![
            (|t| t.header.magic = 0, "magic"),
            (|t| t.header.version = 1, "version"),
            (|t| t.header.run_id = 8, "run"),
            (|t| t.header.actor_id = 2, "actor"),
            (|t| t.header.env_id = 4, "env"),
            (|t| t.header.embodiment = 3, "embodiment"),
            (|t| t.header.flags = 64, "flag"),
            (|t| t.header.flags = flags::FINAL | flags::TERMINAL, "FINAL"),
            (|t| t.goal[1] = f32::NAN, "goal"),
            (|t| t.pose[2] = f32::INFINITY, "pose"),
            (|t| t.depth[100] = f32::INFINITY, "depth"),
            (|t| t.depth[0] = -1.0, "depth"),
            (|t| t.chunk[3][0] = 2.0, "chunk"),
            (|t| t.reward = 1e9, "reward"),
            (|t| t.terms.progress = f32::NAN, "terms"),
            (|t| t.cost_to_go[17] = f32::NAN, "cost-to-go"),
            (|t| t.cost_to_go[0] = 3.5, "cost-to-go"),
        ];
        for (spoil, word) in cases {
            let mut t = record();
            spoil(&mut t);
            let e = validate_transition(&t, &EXPECT).unwrap_err();
            assert!(e.to_string().contains(word), "{word}: {e}");
        }
    }

    #[test]
    fn the_file_encoding_round_trips_and_checks_its_length() {
        let mut t = record();
        t.header.sequence = 77;
        t.depth[5] = 0.25;
        t.terms.progress = -0.5;
        t.cost_to_go[288] = -2.75;
        let bytes = file_format::encode(&t);
        assert_eq!(bytes.len(), file_format::TRANSITION_BYTES);
        assert_eq!(file_format::decode(&bytes).unwrap(), t);
        assert!(matches!(
            file_format::decode(&bytes[1..]),
            Err(RecordError::Length { .. })
        ));
    }

    #[test]
    fn weight_blobs_are_checked_for_length_and_checksum() {
        let payload: Vec<u8> = (0..1001u32).map(|i| (i * 7) as u8).collect();
        let header = WeightHeader::of_blob(3, 1, 8, &payload);
        validate_weights(&header, &payload, 3, 1001).unwrap();
        assert!(matches!(
            validate_weights(&header, &payload[..1000], 3, 1001),
            Err(RecordError::Length { .. })
        ));
        // One flipped bit in several lanes and in the tail (1001 = 15 blocks of 64 + 41);
        // two words of different lanes swapped.
        for at in [0, 4, 60, 500, 959, 960, 1000] {
            let mut torn = payload.clone();
            torn[at] ^= 1;
            assert!(matches!(
                validate_weights(&header, &torn, 3, 1001),
                Err(RecordError::Checksum { .. })
            ));
        }
        let mut swapped = payload.clone();
        swapped[..16].rotate_left(8);
        assert_ne!(blob_checksum(&swapped), blob_checksum(&payload));
        // Fed as f32 slices of any lengths, the checksum is that of their bytes.
        let values: Vec<f32> = (0..300).map(|i| i as f32 * 0.37 - 20.0).collect();
        let bytes: Vec<u8> = values.iter().flat_map(|v| v.to_le_bytes()).collect();
        for cuts in [vec![], vec![1], vec![5, 40, 41], vec![16, 32, 299]] {
            let mut sum = BlobChecksum::new();
            let mut at = 0;
            for cut in cuts.into_iter().chain([300]) {
                sum.f32s(&values[at..cut]);
                at = cut;
            }
            assert_eq!(sum.finish(), blob_checksum(&bytes));
        }
        assert!(matches!(
            validate_weights(&header, &payload, 4, 1001),
            Err(RecordError::ForeignRun { .. })
        ));
    }

    #[test]
    fn runs_have_disjoint_service_names_and_limits_follow_the_fleet() {
        let (a, b) = (ServiceNames::new(1), ServiceNames::new(2));
        assert_ne!(a.transitions, b.transitions);
        assert!(a.weights.starts_with("xnavdp/0000000000000001/"));
        let small = ServiceLimits::for_fleet(2, 2, 5);
        let big = ServiceLimits::for_fleet(16, 8, 75);
        assert!(big.max_publishers > small.max_publishers);
        assert!(big.transition_buffer >= small.transition_buffer && big.transition_buffer <= 256);
    }
}

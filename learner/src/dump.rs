//! MCAP replay dumps: one file per shard, readable by `xnavdp replay` and by Foxglove.
//!
//! | topic                  | schema (JSON encoding)  | what                                     |
//! |------------------------|-------------------------|------------------------------------------|
//! | `/xnavdp/transition`   | none, `xnavdp-transition-v2` | the full record, [`file_format`] bytes and their [`checksum`] (v1: without it) |
//! | `/camera/depth`        | `foxglove.RawImage`     | the depth image (32FC1, metres)          |
//! | `/robot/pose`          | `foxglove.PosesInFrame` | the robot's pose in `map`                |
//! | `/robot/chunk`         | `foxglove.PosesInFrame` | the executed chunk's waypoints in `map`  |
//! | `/map`                 | `foxglove.Grid`         | the scene's occupancy (once, at time 0)  |
//!
//! Message times are a synthetic clock: the actor's vectorised step × the 3 s macro step.
//! The run's config is the metadata record `xnavdp.run` (key `config`, the TOML).
//!
//! A damaged dump is read as far as it can be ([`recover_transitions`]): records whose
//! checksum fails are skipped and counted, a chunk that cannot be decompressed loses its
//! records (counted from the file's index), and a file cut short (no index) keeps every
//! record before the cut.

use std::collections::{BTreeMap, HashMap};
use std::io::BufWriter;
use std::path::{Path, PathBuf};

use base64::Engine;
use base64::engine::general_purpose::STANDARD as BASE64;
use mcap::records::Record;
use mcap::sans_io::{LinearReadEvent, LinearReader, LinearReaderOptions};
use serde::Serialize;
use serde_json::json;
use xnavdp_scenes::{RobotId, RobotMap, SceneSpec};
use xnavdp_shm_protocol::file_format::{self, TRANSITION_BYTES};
use xnavdp_shm_protocol::{
    COST_PATCH_CELLS, DEPTH_HEIGHT, DEPTH_WIDTH, Transition, checksum, flags,
};

use crate::replay::Shard;

pub const TRANSITION_TOPIC: &str = "/xnavdp/transition";
pub const TRANSITION_ENCODING: &str = "xnavdp-transition-v3";
/// The encoding of dumps written before records carried a checksum (still read).
const TRANSITION_ENCODING_V1: &str = "xnavdp-transition-v1";
const TRANSITION_ENCODING_V2: &str = "xnavdp-transition-v2";
/// v1 and v2 records predate the cost-to-go patch (protocol 3): they end without it and
/// decode with a zero patch.
const PATCH_BYTES: usize = 4 * COST_PATCH_CELLS;
/// Longest record the reader accepts in a file of fewer bytes ([`Records`]).
const MIN_RECORD_LIMIT: usize = 16 << 20;
const MACRO_STEP_NS: u64 = 3_000_000_000;

#[derive(Debug, thiserror::Error)]
pub enum DumpError {
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("{path} is not a readable MCAP file: {detail}")]
    Mcap { path: PathBuf, detail: String },
    #[error("{path}: transition message {index} is malformed: {detail}")]
    Record {
        path: PathBuf,
        index: usize,
        detail: String,
    },
}

fn mcap_err(path: &Path) -> impl Fn(mcap::McapError) -> DumpError + '_ {
    move |e| DumpError::Mcap {
        path: path.to_path_buf(),
        detail: e.to_string(),
    }
}

/// Minimal JSON schemas of the Foxglove well-known types used here (field names and types
/// as Foxglove defines them; bytes as base64 strings, as its JSON encoding requires).
fn schema(name: &str) -> String {
    let time = json!({"type": "object", "properties": {"sec": {"type": "integer"}, "nsec": {"type": "integer"}}});
    let vec3 = json!({"type": "object", "properties": {"x": {"type": "number"}, "y": {"type": "number"}, "z": {"type": "number"}}});
    let quat = json!({"type": "object", "properties": {"x": {"type": "number"}, "y": {"type": "number"}, "z": {"type": "number"}, "w": {"type": "number"}}});
    let pose = json!({"type": "object", "properties": {"position": vec3, "orientation": quat}});
    let body = match name {
        "foxglove.RawImage" => json!({
            "timestamp": time, "frame_id": {"type": "string"}, "width": {"type": "integer"},
            "height": {"type": "integer"}, "encoding": {"type": "string"},
            "step": {"type": "integer"}, "data": {"type": "string", "contentEncoding": "base64"}
        }),
        "foxglove.PosesInFrame" => json!({
            "timestamp": time, "frame_id": {"type": "string"},
            "poses": {"type": "array", "items": pose}
        }),
        _ => json!({
            "timestamp": time, "frame_id": {"type": "string"}, "pose": pose,
            "column_count": {"type": "integer"},
            "cell_size": {"type": "object", "properties": {"x": {"type": "number"}, "y": {"type": "number"}}},
            "row_stride": {"type": "integer"}, "cell_stride": {"type": "integer"},
            "fields": {"type": "array", "items": {"type": "object", "properties": {
                "name": {"type": "string"}, "offset": {"type": "integer"}, "type": {"type": "integer"}}}},
            "data": {"type": "string", "contentEncoding": "base64"}
        }),
    };
    json!({"title": name, "type": "object", "properties": body}).to_string()
}

fn stamp(ns: u64) -> serde_json::Value {
    json!({"sec": ns / 1_000_000_000, "nsec": ns % 1_000_000_000})
}

fn yaw_quat(yaw: f64) -> serde_json::Value {
    json!({"x": 0.0, "y": 0.0, "z": (yaw / 2.0).sin(), "w": (yaw / 2.0).cos()})
}

/// The executed chunk (network units: scaled per-step deltas) as world points.
fn chunk_in_map(t: &Transition, scale: f64) -> Vec<[f64; 2]> {
    let [x, y, yaw] = t.pose.map(f64::from);
    let (s, c) = yaw.sin_cos();
    let mut local = [0.0f64, 0.0];
    t.chunk
        .iter()
        .map(|d| {
            local[0] += f64::from(d[0]) / scale;
            local[1] += f64::from(d[1]) / scale;
            [
                x + c * local[0] - s * local[1],
                y + s * local[0] + c * local[1],
            ]
        })
        .collect()
}

/// Writes `shard` to `path` atomically (`path.tmp`, then renamed). `scene` adds the
/// occupancy grid (for the nominal robot's height band); `config` is the run's TOML;
/// `action_scale` turns chunks back into metres.
pub fn write_shard(
    path: &Path,
    shard: &Shard,
    scene: Option<&SceneSpec>,
    config: &str,
    action_scale: f64,
) -> Result<usize, DumpError> {
    let io = |p: &Path| {
        let p = p.to_path_buf();
        move |source| DumpError::Io { path: p, source }
    };
    if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).map_err(io(dir))?;
    }
    let tmp = path.with_extension("mcap.tmp");
    let file = std::fs::File::create(&tmp).map_err(io(&tmp))?;
    let err = mcap_err(path);
    let mut w = mcap::WriteOptions::new()
        .profile("")
        .library(concat!("xnavdp ", env!("CARGO_PKG_VERSION")))
        .create(BufWriter::new(file))
        .map_err(&err)?;
    let none = BTreeMap::new();
    let raw = w
        .add_channel(0, TRANSITION_TOPIC, TRANSITION_ENCODING, &none)
        .map_err(&err)?;
    let channel = |w: &mut mcap::Writer<_>, topic: &str, name: &str| -> Result<u16, DumpError> {
        let id = w
            .add_schema(name, "jsonschema", schema(name).as_bytes())
            .map_err(&err)?;
        w.add_channel(id, topic, "json", &none).map_err(&err)
    };
    let depth = channel(&mut w, "/camera/depth", "foxglove.RawImage")?;
    let pose = channel(&mut w, "/robot/pose", "foxglove.PosesInFrame")?;
    let chunk = channel(&mut w, "/robot/chunk", "foxglove.PosesInFrame")?;
    let grid = channel(&mut w, "/map", "foxglove.Grid")?;
    w.write_metadata(&mcap::records::Metadata {
        name: "xnavdp.run".into(),
        metadata: BTreeMap::from([("config".to_string(), config.to_string())]),
    })
    .map_err(&err)?;
    let mut seq = 0u32;
    let mut put = |w: &mut mcap::Writer<_>, channel_id: u16, time: u64, data: &[u8]| {
        seq = seq.wrapping_add(1);
        w.write_to_known_channel(
            &mcap::records::MessageHeader {
                channel_id,
                sequence: seq,
                log_time: time,
                publish_time: time,
            },
            data,
        )
        .map_err(&err)
    };
    if let Some(spec) = scene {
        let map = RobotMap::build(spec, RobotId::Dingo.body());
        let g = map.geometry();
        let cells: Vec<u8> = map
            .obstacles
            .occupied
            .iter()
            .map(|&o| if o { 100 } else { 0 })
            .collect();
        let msg = json!({
            "timestamp": stamp(0), "frame_id": "map",
            "pose": {"position": {"x": g.origin[0], "y": g.origin[1], "z": 0.0}, "orientation": yaw_quat(0.0)},
            "column_count": g.width, "cell_size": {"x": g.resolution, "y": g.resolution},
            "row_stride": g.width, "cell_stride": 1,
            "fields": [{"name": "occupied", "offset": 0, "type": 1}],
            "data": BASE64.encode(&cells),
        });
        put(&mut w, grid, 0, msg.to_string().as_bytes())?;
    }
    let mut n = 0;
    for t in shard.iter() {
        let time = t.header.actor_steps * MACRO_STEP_NS;
        let mut record = file_format::encode(t);
        record.extend(checksum(&record).to_le_bytes());
        put(&mut w, raw, time, &record)?;
        let bytes: Vec<u8> = t.depth.iter().flat_map(|d| d.to_le_bytes()).collect();
        let image = json!({
            "timestamp": stamp(time), "frame_id": format!("camera_env{}", t.header.env_id),
            "width": DEPTH_WIDTH, "height": DEPTH_HEIGHT, "encoding": "32FC1",
            "step": 4 * DEPTH_WIDTH, "data": BASE64.encode(&bytes),
        });
        put(&mut w, depth, time, image.to_string().as_bytes())?;
        let [x, y, yaw] = t.pose.map(f64::from);
        let robot = json!({
            "timestamp": stamp(time), "frame_id": "map",
            "poses": [{"position": {"x": x, "y": y, "z": 0.0}, "orientation": yaw_quat(yaw)}],
        });
        put(&mut w, pose, time, robot.to_string().as_bytes())?;
        let points: Vec<serde_json::Value> = chunk_in_map(t, action_scale)
            .iter()
            .map(|p| json!({"position": {"x": p[0], "y": p[1], "z": 0.0}, "orientation": yaw_quat(0.0)}))
            .collect();
        let path_msg = json!({"timestamp": stamp(time), "frame_id": "map", "poses": points});
        put(&mut w, chunk, time, path_msg.to_string().as_bytes())?;
        n += 1;
    }
    w.finish().map_err(&err)?;
    drop(w);
    std::fs::rename(&tmp, path).map_err(io(path))?;
    Ok(n)
}

/// Message `index` of `path` as a transition record: its bytes, checked against their
/// checksum from v2 on.
fn decode_record(
    path: &Path,
    index: usize,
    encoding: &str,
    data: &[u8],
) -> Result<Transition, DumpError> {
    let bad = |detail: String| DumpError::Record {
        path: path.to_path_buf(),
        index,
        detail,
    };
    let old = encoding == TRANSITION_ENCODING_V1 || encoding == TRANSITION_ENCODING_V2;
    let len = if old {
        TRANSITION_BYTES - PATCH_BYTES
    } else {
        TRANSITION_BYTES
    };
    let record = if encoding == TRANSITION_ENCODING_V1 {
        data
    } else {
        let (record, sum) = data
            .split_at_checked(len)
            .filter(|(_, sum)| sum.len() == 8)
            .ok_or_else(|| bad(format!("{} bytes, expected {}", data.len(), len + 8)))?;
        let stored = u64::from_le_bytes(sum.try_into().expect("8 bytes"));
        if checksum(record) != stored {
            return Err(bad(
                "its checksum does not match (the file is damaged)".into()
            ));
        }
        record
    };
    if old && record.len() == len {
        let mut padded = record.to_vec();
        padded.resize(TRANSITION_BYTES, 0);
        return file_format::decode(&padded).map_err(|e| bad(e.to_string()));
    }
    file_format::decode(record).map_err(|e| bad(e.to_string()))
}

/// The whole records of a dump that may be damaged, and what could not be read.
#[derive(Debug, Default)]
pub struct Recovered {
    pub transitions: Vec<Transition>,
    /// Records skipped because their checksum or contents were wrong.
    pub corrupt: u64,
    /// Records lost in chunks that could not be read (counted from the file's index).
    pub lost: u64,
    /// Why the first unreadable part could not be read, if any part was.
    pub damage: Option<String>,
}

impl Recovered {
    pub fn is_whole(&self) -> bool {
        self.corrupt == 0 && self.damage.is_none()
    }
}

/// Every whole transition record of a dump, in file order (decoded, not yet validated),
/// and what was damaged; a file that is not MCAP at all comes back with no records and its
/// damage. Only a file that cannot be read is an error.
pub fn recover_transitions(path: &Path) -> Result<Recovered, DumpError> {
    let bytes = std::fs::read(path).map_err(|source| DumpError::Io {
        path: path.to_path_buf(),
        source,
    })?;
    // The MCAP reader is third-party code on damaged bytes: a panic in it is damage too.
    Ok(
        std::panic::catch_unwind(|| recover_from(path, &bytes)).unwrap_or_else(|_| Recovered {
            damage: Some("the MCAP reader failed on its bytes".into()),
            ..Recovered::default()
        }),
    )
}

/// One record of a chunk, and whether its own checksum vouches for it (v2).
type Decoded = Result<(Transition, bool), String>;

/// The records of an MCAP byte range with chunks unpacked, every record's length checked
/// against a limit before anything is reserved for it: `mcap::MessageStream` and
/// `Summary::stream_chunk` reserve whatever a damaged length field claims, and a failed
/// allocation aborts the process instead of returning an error.
struct Records<'a> {
    buf: &'a [u8],
    reader: LinearReader,
}

impl<'a> Records<'a> {
    /// `file`: `buf` starts with the MCAP magic (else it is one record, e.g. a chunk).
    fn new(buf: &'a [u8], file: bool) -> Records<'a> {
        let options = LinearReaderOptions::default()
            .with_skip_start_magic(!file)
            .with_skip_end_magic(true)
            .with_validate_chunk_crcs(true)
            .with_record_length_limit(buf.len().max(MIN_RECORD_LIMIT));
        Records {
            buf,
            reader: LinearReader::new_with_options(options),
        }
    }
}

impl Iterator for Records<'_> {
    type Item = Result<Record<'static>, mcap::McapError>;

    fn next(&mut self) -> Option<Self::Item> {
        while let Some(event) = self.reader.next_event() {
            match event {
                Ok(LinearReadEvent::ReadRequest(need)) => {
                    let len = need.min(self.buf.len());
                    self.reader.insert(len).copy_from_slice(&self.buf[..len]);
                    self.reader.notify_read(len);
                    self.buf = &self.buf[len..];
                }
                Ok(LinearReadEvent::Record { data, opcode }) => {
                    return Some(mcap::parse_record(opcode, data).map(Record::into_owned));
                }
                Err(e) => return Some(Err(e)),
            }
        }
        None
    }
}

/// What the channels of a dump carry, by id: (topic, message encoding).
type Channels = HashMap<u16, (String, String)>;

fn recover_from(path: &Path, bytes: &[u8]) -> Recovered {
    // A message as a transition record, if its channel carries them.
    let decode = |channels: &mut Channels, index: usize, r: Record<'_>| -> Option<Decoded> {
        match r {
            Record::Channel(c) => {
                channels.insert(c.id, (c.topic, c.message_encoding));
                None
            }
            Record::Message { header, data } => {
                let (topic, encoding) = channels.get(&header.channel_id)?;
                (topic == TRANSITION_TOPIC).then(|| {
                    let checked = encoding != TRANSITION_ENCODING_V1;
                    decode_record(path, index, encoding, &data)
                        .map(|t| (t, checked))
                        .map_err(|e| e.to_string())
                })
            }
            _ => None,
        }
    };
    let mut out = Recovered::default();
    let keep = |out: &mut Recovered, d: Decoded| match d {
        Ok((t, _)) => out.transitions.push(t),
        Err(e) => {
            out.corrupt += 1;
            out.damage.get_or_insert(e);
        }
    };
    // From start to end, checking every chunk's CRC: a whole file ends here.
    let mut channels = Channels::new();
    let mut index = 0;
    let mut stopped = None;
    if bytes.get(..8) != Some(mcap::MAGIC) {
        stopped = Some("it is not an MCAP file (no MCAP magic)".to_string());
    } else {
        for r in Records::new(bytes, true) {
            match r {
                Ok(Record::Footer(_)) => break,
                Ok(r) => {
                    let message = matches!(r, Record::Message { .. });
                    if let Some(d) = decode(&mut channels, index, r) {
                        keep(&mut out, d);
                    }
                    index += usize::from(message);
                }
                Err(e) => {
                    stopped = Some(format!("it has a damaged or cut-off part: {e}"));
                    break;
                }
            }
        }
    }
    let Some(damage) = stopped else {
        // The reader ends cleanly at a record boundary: a file cut there lacks its end.
        if mcap::read::footer(bytes).is_err() {
            out.damage
                .get_or_insert("it is cut short (no end of file)".into());
        }
        return out;
    };
    // A damaged file that still has its index: chunk by chunk, so a bad chunk loses only
    // its own records. A chunk's CRC is checked after its records are read, so in a chunk
    // that fails only the records their own checksum vouches for are kept.
    let summary = match mcap::Summary::read(bytes) {
        Ok(Some(summary)) => summary,
        _ => {
            out.damage = Some(damage);
            return out;
        }
    };
    let mut out = Recovered {
        damage: Some(damage),
        ..Recovered::default()
    };
    let mut channels: Channels = summary
        .channels
        .iter()
        .map(|(&id, c)| (id, (c.topic.clone(), c.message_encoding.clone())))
        .collect();
    let mut index = 0;
    for chunk in &summary.chunk_indexes {
        let range = usize::try_from(chunk.chunk_start_offset)
            .ok()
            .zip(usize::try_from(chunk.chunk_length).ok())
            .and_then(|(start, len)| bytes.get(start..start.checked_add(len)?))
            .filter(|r| r.len() >= 9);
        let mut records: Vec<Decoded> = Vec::new();
        let failed = match range {
            None => true,
            Some(range) => Records::new(range, false)
                .filter_map(|r| match r {
                    Ok(r) => {
                        let message = matches!(r, Record::Message { .. });
                        records.extend(decode(&mut channels, index, r));
                        index += usize::from(message);
                        None
                    }
                    Err(e) => Some(e),
                })
                .next()
                .is_some(),
        };
        let mut read = 0u64;
        for d in records {
            if failed && !matches!(d, Ok((_, true))) {
                continue;
            }
            read += 1;
            keep(&mut out, d);
        }
        if failed {
            let listed = summary
                .read_message_indexes(bytes, chunk)
                .ok()
                .and_then(|ix| {
                    ix.iter()
                        .find(|(c, _)| c.topic == TRANSITION_TOPIC)
                        .map(|(_, entries)| entries.len() as u64)
                })
                .unwrap_or(0);
            out.lost += listed.saturating_sub(read);
        }
    }
    out
}

/// Every transition record of a dump, in file order (decoded, not yet validated); any
/// damage is an error.
pub fn read_transitions(path: &Path) -> Result<Vec<Transition>, DumpError> {
    let r = recover_transitions(path)?;
    match r.damage {
        None => Ok(r.transitions),
        Some(detail) => Err(DumpError::Mcap {
            path: path.to_path_buf(),
            detail,
        }),
    }
}

/// What `xnavdp replay inspect` reports.
#[derive(Clone, Debug, Default, PartialEq, Serialize)]
pub struct Inspection {
    pub messages: u64,
    pub channels: BTreeMap<String, u64>,
    pub transitions: u64,
    /// Transitions per robot.
    pub embodiments: BTreeMap<String, u64>,
    pub reward_min: f64,
    pub reward_mean: f64,
    pub reward_max: f64,
    /// Terminal transitions (episode ends) and successes among them.
    pub episodes: u64,
    pub successes: u64,
    pub eval_transitions: u64,
    pub policy_versions: [u64; 2],
    /// Message log times (ns).
    pub time_range_ns: [u64; 2],
    pub metadata: BTreeMap<String, BTreeMap<String, String>>,
}

/// Reads a dump and summarises it.
pub fn inspect(path: &Path) -> Result<Inspection, DumpError> {
    let bytes = std::fs::read(path).map_err(|source| DumpError::Io {
        path: path.to_path_buf(),
        source,
    })?;
    let err = mcap_err(path);
    let mut r = Inspection {
        reward_min: f64::INFINITY,
        reward_max: f64::NEG_INFINITY,
        policy_versions: [u64::MAX, 0],
        time_range_ns: [u64::MAX, 0],
        ..Inspection::default()
    };
    let mut reward_sum = 0.0;
    for (index, m) in mcap::MessageStream::new(&bytes).map_err(&err)?.enumerate() {
        let m = m.map_err(&err)?;
        r.messages += 1;
        *r.channels.entry(m.channel.topic.clone()).or_default() += 1;
        r.time_range_ns = [
            r.time_range_ns[0].min(m.log_time),
            r.time_range_ns[1].max(m.log_time),
        ];
        if m.channel.topic != TRANSITION_TOPIC {
            continue;
        }
        let t = decode_record(path, index, &m.channel.message_encoding, &m.data)?;
        r.transitions += 1;
        let robot = RobotId::ALL
            .get(t.header.embodiment as usize)
            .map_or("unknown", |r| r.as_str());
        *r.embodiments.entry(robot.to_string()).or_default() += 1;
        let reward = f64::from(t.reward);
        reward_sum += reward;
        r.reward_min = r.reward_min.min(reward);
        r.reward_max = r.reward_max.max(reward);
        let f = t.header.flags;
        r.episodes += u64::from(f & flags::TERMINAL != 0);
        r.successes += u64::from(f & flags::SUCCESS != 0);
        r.eval_transitions += u64::from(f & flags::EVAL != 0);
        let v = t.header.policy_version;
        r.policy_versions = [r.policy_versions[0].min(v), r.policy_versions[1].max(v)];
    }
    if r.transitions == 0 {
        r.reward_min = 0.0;
        r.reward_max = 0.0;
        r.policy_versions = [0, 0];
    } else {
        r.reward_mean = reward_sum / r.transitions as f64;
    }
    if r.messages == 0 {
        r.time_range_ns = [0, 0];
    }
    let summary = mcap::Summary::read(&bytes).map_err(&err)?;
    if let Some(summary) = summary {
        for index in &summary.metadata_indexes {
            let meta = mcap::read::metadata(&bytes, index).map_err(&err)?;
            r.metadata.insert(meta.name, meta.metadata);
        }
    }
    Ok(r)
}

#[cfg(test)]
mod tests {
    use super::*;
    use xnavdp_shm_protocol::{CHUNK_LEN, DEPTH_PIXELS, RecordHeader, RewardTerms};

    fn record(env: u32, seq: u64, robot: u32, flags: u32) -> Transition {
        let mut header = RecordHeader::new(1, 0);
        header.env_id = env;
        header.sequence = seq;
        header.embodiment = robot;
        header.flags = flags;
        header.policy_version = seq / 2;
        header.actor_steps = seq;
        Transition {
            header,
            goal: [1.0, 2.0],
            pose: [3.0, 1.0, 0.5],
            depth: [1.25; DEPTH_PIXELS],
            chunk: [[0.4, 0.0]; CHUNK_LEN],
            reward: seq as f32 - 2.0,
            terms: RewardTerms::default(),
            steps: 30,
            cost_to_go: [0.0; xnavdp_shm_protocol::COST_PATCH_CELLS],
        }
    }

    #[test]
    fn a_dump_reads_back_exactly_and_its_inspection_counts_match() {
        let mut shard = Shard::new(2, 10);
        for seq in 0..6 {
            let f = if seq == 3 {
                flags::TERMINAL | flags::SUCCESS
            } else {
                0
            };
            shard.push(&record((seq % 2) as u32, seq, (seq % 3) as u32, f));
        }
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("replay/shard-0.mcap");
        let scene = xnavdp_scenes::split::entries(xnavdp_scenes::split::Split::Train)[0].generate();
        let n = write_shard(&path, &shard, Some(&scene), "preset = \"quick\"", 4.0).unwrap();
        assert_eq!(n, 6);
        let back = read_transitions(&path).unwrap();
        let held: Vec<Transition> = shard.iter().copied().collect();
        assert_eq!(back, held);
        let r = inspect(&path).unwrap();
        assert_eq!(r.transitions, 6);
        assert_eq!(r.messages, 6 * 4 + 1);
        assert_eq!(r.channels["/camera/depth"], 6);
        assert_eq!(r.channels["/map"], 1);
        assert_eq!(r.embodiments["dingo"], 2);
        assert_eq!((r.episodes, r.successes), (1, 1));
        assert_eq!(r.policy_versions, [0, 2]);
        assert_eq!((r.reward_min, r.reward_max), (-2.0, 3.0));
        assert_eq!(r.metadata["xnavdp.run"]["config"], "preset = \"quick\"");
        // The chunk channel places the waypoints along the robot's heading.
        let pts = chunk_in_map(&held[0], 4.0);
        assert!((pts[23][0] - (3.0 + 2.4 * 0.5f64.cos())).abs() < 1e-4);

        std::fs::write(&path, b"not an mcap file").unwrap();
        assert!(matches!(inspect(&path), Err(DumpError::Mcap { .. })));
        let full = std::fs::read(dir.path().join("replay/shard-0.mcap"));
        assert!(full.is_ok());
    }

    #[test]
    fn a_damaged_dump_keeps_its_whole_records_and_says_what_it_lost() {
        // Enough records for several chunks.
        let mut shard = Shard::new(2, 200);
        for seq in 0..120 {
            let mut t = record((seq % 2) as u32, seq, 0, 0);
            // Incompressible depth, so the records fill several chunks.
            let mut x = seq.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1;
            for d in &mut t.depth {
                x ^= x << 13;
                x ^= x >> 7;
                x ^= x << 17;
                *d = (x >> 40) as f32 / 1e4;
            }
            shard.push(&t);
        }
        let held: Vec<Transition> = shard.iter().copied().collect();
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("shard-0.mcap");
        write_shard(&path, &shard, None, "", 4.0).unwrap();
        let whole = std::fs::read(&path).unwrap();
        let r = recover_transitions(&path).unwrap();
        assert!(r.is_whole() && r.lost == 0);
        assert_eq!(r.transitions, held);
        let is_prefix_of_held =
            |kept: &[Transition]| held.iter().filter(|t| kept.contains(t)).count() == kept.len();

        // Cut off at 60 %: no index, every record before the cut is kept.
        std::fs::write(&path, &whole[..whole.len() * 6 / 10]).unwrap();
        let r = recover_transitions(&path).unwrap();
        assert!(r.damage.as_deref().unwrap().contains("cut-off"), "{r:?}");
        assert!(
            (20..120).contains(&r.transitions.len()),
            "kept {}",
            r.transitions.len()
        );
        assert_eq!(r.transitions[..], held[..r.transitions.len()]);
        assert!(read_transitions(&path).is_err());
        // Cut at a record boundary, or nothing left: the reader ends cleanly, the missing
        // end is the damage.
        for len in [0, 8, whole.len() - 8] {
            std::fs::write(&path, &whole[..len]).unwrap();
            let r = recover_transitions(&path).unwrap();
            assert!(!r.is_whole(), "a file cut to {len} bytes reads as whole");
            assert_eq!(r.transitions[..], held[..r.transitions.len()]);
        }

        // A flipped byte inside the data: never a wrong record; the damage is reported and
        // the other chunks are kept. (A flip in a message's framing fails the chunk's CRC
        // but costs no record, so only the flips together must cost one.)
        let mut cost = 0;
        for at in [whole.len() / 3, whole.len() * 2 / 5, whole.len() / 2] {
            let mut flipped = whole.clone();
            flipped[at] ^= 0x40;
            std::fs::write(&path, &flipped).unwrap();
            let r = recover_transitions(&path).unwrap();
            assert!(
                !r.is_whole(),
                "a flip at {at} of {} went unnoticed",
                whole.len()
            );
            assert!(is_prefix_of_held(&r.transitions), "a wrong record was kept");
            let accounted = r.transitions.len() as u64 + r.corrupt + r.lost;
            cost += r.corrupt + r.lost;
            // The file keeps its index: every record is kept, skipped or counted lost.
            assert!(
                r.transitions.len() >= 60 && accounted == 120,
                "{accounted}: {r:?}"
            );
            let e = read_transitions(&path).unwrap_err().to_string();
            assert!(e.contains("shard-0.mcap"), "{e}");
        }
        assert!(cost >= 1, "no flip cost a record");

        // Lengths that claim more than there is are damage, never an allocation (which
        // would abort the process): the first chunk's record length and its decompressed
        // size set absurdly large.
        let mut at = 8;
        while whole[at] != 0x06 {
            at += 9 + u64::from_le_bytes(whole[at + 1..at + 9].try_into().unwrap()) as usize;
        }
        for field in [at + 1, at + 25] {
            let mut bad = whole.clone();
            bad[field..field + 8].copy_from_slice(&(u64::MAX / 3).to_le_bytes());
            std::fs::write(&path, &bad).unwrap();
            let r = recover_transitions(&path).unwrap();
            assert!(!r.is_whole(), "field at {field}");
            assert!(is_prefix_of_held(&r.transitions));
        }
    }
}

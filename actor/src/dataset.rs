//! Imitation data from the oracle, like NavDP's embodiment-blind data (issue 4, REFERENCE §1):
//! poses along and near expert paths of the nominal robot on the train scenes, the depth
//! image there, the goal in the robot frame, and the label = the expert's next 24 waypoints
//! in the robot frame. Generated in parallel over scenes, written as safetensors so training
//! can be rerun (and the file read from PyTorch).

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use safetensors::tensor::{Dtype, SafeTensors, TensorView};
use serde::{Deserialize, Serialize};
use xnavdp_scenes::astar::CostToGo;
use xnavdp_scenes::camera::{CameraPose, DepthCamera};
use xnavdp_scenes::episode::{EpisodeConfig, sample_episodes};
use xnavdp_scenes::raycast::SceneRaycaster;
use xnavdp_scenes::split::{self, Split};
use xnavdp_scenes::{RobotId, RobotMap, SceneError};

use crate::embodiment::Embodiment;
use crate::oracle::{CHUNK_LEN, descend, expert_grid, local_path, path_chunk};

/// The file format this build reads and writes.
pub const DATASET_FORMAT_VERSION: u32 = 1;
const FORMAT: &str = "xnavdp-imitation";

/// How the data is drawn.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct DatasetConfig {
    pub split: Split,
    /// Use only the first `max_scenes` scenes of the split (all when `None`).
    pub max_scenes: Option<usize>,
    /// The nominal robot (REFERENCE: pretraining is Dingo only).
    pub robot: RobotId,
    pub episodes_per_scene: usize,
    /// Spacing of sampled poses along each expert path (m).
    pub stride_m: f64,
    /// Gaussian noise on the pose off the path (m) and on the heading off the path tangent
    /// (rad): "near expert paths".
    pub position_noise_m: f64,
    pub heading_noise_rad: f64,
    pub seed: u64,
}

impl Default for DatasetConfig {
    fn default() -> Self {
        DatasetConfig {
            split: Split::Train,
            max_scenes: None,
            robot: RobotId::Dingo,
            episodes_per_scene: 8,
            stride_m: 0.5,
            position_noise_m: 0.1,
            heading_noise_rad: 0.3,
            seed: 0,
        }
    }
}

#[derive(Debug, thiserror::Error)]
pub enum DatasetError {
    #[error(transparent)]
    Scene(#[from] SceneError),
    #[error("cannot read or write {path}: {source}")]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("{path} is not a safetensors file: {reason}")]
    NotSafetensors { path: PathBuf, reason: String },
    #[error("{path}: {reason}")]
    Invalid { path: PathBuf, reason: String },
}

/// Samples in memory: depth in millimetres (0 = no reading), goals and waypoints in metres.
#[derive(Clone, Debug, PartialEq)]
pub struct Dataset {
    pub width: u32,
    pub height: u32,
    /// `len × height × width`, row-major, top row first.
    pub depth_mm: Vec<u16>,
    pub goals: Vec<[f32; 2]>,
    /// The expert's next [`CHUNK_LEN`] waypoints in the robot frame.
    pub waypoints: Vec<[[f32; 2]; CHUNK_LEN]>,
    /// The config that made it, as JSON.
    pub config: String,
}

impl Dataset {
    pub fn len(&self) -> usize {
        self.goals.len()
    }

    pub fn is_empty(&self) -> bool {
        self.goals.is_empty()
    }

    /// Sample `i`'s depth image in metres.
    pub fn depth_m(&self, i: usize) -> Vec<f32> {
        let n = (self.width * self.height) as usize;
        self.depth_mm[i * n..(i + 1) * n]
            .iter()
            .map(|&d| f32::from(d) / 1000.0)
            .collect()
    }
}

/// Runs the expert over the split's scenes, scenes in parallel, in a fixed order.
pub fn generate(config: &DatasetConfig) -> Result<Dataset, DatasetError> {
    use rayon::prelude::*;
    let embodiment = Embodiment::builtin(config.robot);
    let mut entries = split::entries(config.split);
    entries.truncate(config.max_scenes.unwrap_or(entries.len()));
    let parts: Vec<Dataset> = entries
        .par_iter()
        .enumerate()
        .map(|(k, e)| {
            scene_samples(
                &e.generate(),
                &embodiment,
                config,
                config.seed.wrapping_add(k as u64),
            )
        })
        .collect::<Result<_, _>>()?;
    let camera = embodiment.intrinsics();
    let mut all = Dataset {
        width: camera.width,
        height: camera.height,
        depth_mm: Vec::new(),
        goals: Vec::new(),
        waypoints: Vec::new(),
        // Plain data serialises.
        config: serde_json::to_string(config).expect("config serialises"),
    };
    for p in parts {
        all.depth_mm.extend(p.depth_mm);
        all.goals.extend(p.goals);
        all.waypoints.extend(p.waypoints);
    }
    Ok(all)
}

fn scene_samples(
    spec: &xnavdp_scenes::SceneSpec,
    embodiment: &Embodiment,
    config: &DatasetConfig,
    seed: u64,
) -> Result<Dataset, DatasetError> {
    let map = RobotMap::build(spec, embodiment.body);
    let grid = expert_grid(&map);
    let caster = SceneRaycaster::new(spec)?;
    let camera = DepthCamera::new(embodiment.intrinsics());
    let episodes = sample_episodes(
        &map,
        &EpisodeConfig {
            count: config.episodes_per_scene,
            ..EpisodeConfig::default()
        },
        seed,
    )?;
    let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x5eed);
    let g = map.geometry();
    let mut out = Dataset {
        width: camera.intrinsics.width,
        height: camera.intrinsics.height,
        depth_mm: Vec::new(),
        goals: Vec::new(),
        waypoints: Vec::new(),
        config: String::new(),
    };
    let mut image = vec![0.0f32; camera.intrinsics.pixel_count()];
    for episode in &episodes {
        let goal = g.require_cell(episode.goal)?;
        let field = CostToGo::from_goal(&grid, goal);
        let path = descend(&map, &grid, &field, episode.start, f64::INFINITY);
        let mut since = f64::INFINITY;
        for w in path.windows(2) {
            since += (w[1][0] - w[0][0]).hypot(w[1][1] - w[0][1]);
            if since < config.stride_m {
                continue;
            }
            since = 0.0;
            let tangent = (w[1][1] - w[0][1]).atan2(w[1][0] - w[0][0]);
            let p = [
                w[0][0] + config.position_noise_m * gaussian(&mut rng),
                w[0][1] + config.position_noise_m * gaussian(&mut rng),
            ];
            let yaw = tangent + config.heading_noise_rad * gaussian(&mut rng);
            // Perturbed poses stay where the robot could stand.
            if !g.cell_at(p).is_some_and(|c| map.is_free(c)) {
                continue;
            }
            let label = path_chunk(&local_path(&map, &grid, &field, p, yaw));
            camera.render(
                &caster,
                &CameraPose::mounted(&embodiment.body, p[0], p[1], yaw),
                &mut image,
            )?;
            out.depth_mm.extend(
                image
                    .iter()
                    .map(|&d| (d * 1000.0).round().clamp(0.0, 65535.0) as u16),
            );
            let (s, c) = yaw.sin_cos();
            let (dx, dy) = (episode.goal[0] - p[0], episode.goal[1] - p[1]);
            out.goals
                .push([(c * dx + s * dy) as f32, (-s * dx + c * dy) as f32]);
            let mut wp = [[0.0f32; 2]; CHUNK_LEN];
            for (dst, src) in wp.iter_mut().zip(&label) {
                *dst = [src[0] as f32, src[1] as f32];
            }
            out.waypoints.push(wp);
        }
    }
    Ok(out)
}

fn gaussian(rng: &mut ChaCha8Rng) -> f64 {
    let u1: f64 = rng.random_range(f64::EPSILON..1.0);
    let u2: f64 = rng.random_range(0.0..1.0);
    (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()
}

fn bytes_of<T: Copy>(v: &[T], f: impl Fn(T) -> Vec<u8>) -> Vec<u8> {
    v.iter().flat_map(|&x| f(x)).collect()
}

/// Writes `PATH` atomically (via `PATH.tmp`): tensors `depth_mm` (U16, N×H×W), `goal`
/// (F32, N×2) and `waypoints` (F32, N×24×2), with the format and config in the metadata.
pub fn save(data: &Dataset, path: &Path) -> Result<(), DatasetError> {
    let n = data.len();
    let (h, w) = (data.height as usize, data.width as usize);
    let depth = bytes_of(&data.depth_mm, |d| d.to_le_bytes().to_vec());
    let goals = bytes_of(&data.goals, |g| {
        g.iter().flat_map(|v| v.to_le_bytes()).collect()
    });
    let wps = bytes_of(&data.waypoints, |c| {
        c.iter().flatten().flat_map(|v| v.to_le_bytes()).collect()
    });
    let invalid = |reason: String| DatasetError::Invalid {
        path: path.to_path_buf(),
        reason,
    };
    let views = [
        (
            "depth_mm",
            TensorView::new(Dtype::U16, vec![n, h, w], &depth),
        ),
        ("goal", TensorView::new(Dtype::F32, vec![n, 2], &goals)),
        (
            "waypoints",
            TensorView::new(Dtype::F32, vec![n, CHUNK_LEN, 2], &wps),
        ),
    ];
    let mut tensors = Vec::with_capacity(3);
    for (name, view) in views {
        tensors.push((name, view.map_err(|e| invalid(e.to_string()))?));
    }
    let meta = HashMap::from([
        ("format".to_string(), FORMAT.to_string()),
        (
            "format_version".to_string(),
            DATASET_FORMAT_VERSION.to_string(),
        ),
        ("config".to_string(), data.config.clone()),
    ]);
    let bytes = safetensors::serialize(tensors, Some(meta)).map_err(|e| invalid(e.to_string()))?;
    let io = |p: &Path| {
        let p = p.to_path_buf();
        move |source| DatasetError::Io { path: p, source }
    };
    if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).map_err(io(dir))?;
    }
    let tmp = path.with_extension("tmp");
    std::fs::write(&tmp, bytes).map_err(io(&tmp))?;
    std::fs::rename(&tmp, path).map_err(io(path))
}

/// Reads a dataset written by [`save`], checking format, version, dtypes and shapes.
pub fn load(path: &Path) -> Result<Dataset, DatasetError> {
    let bytes = std::fs::read(path).map_err(|source| DatasetError::Io {
        path: path.to_path_buf(),
        source,
    })?;
    let invalid = |reason: String| DatasetError::Invalid {
        path: path.to_path_buf(),
        reason,
    };
    let st = SafeTensors::deserialize(&bytes).map_err(|e| DatasetError::NotSafetensors {
        path: path.to_path_buf(),
        reason: e.to_string(),
    })?;
    let (_, meta) = SafeTensors::read_metadata(&bytes).map_err(|e| invalid(e.to_string()))?;
    let meta = meta.metadata().clone().unwrap_or_default();
    if meta.get("format").map(String::as_str) != Some(FORMAT) {
        return Err(invalid(format!(
            "not an xnavdp imitation dataset (format {:?})",
            meta.get("format")
        )));
    }
    let version = meta.get("format_version").cloned().unwrap_or_default();
    if version != DATASET_FORMAT_VERSION.to_string() {
        return Err(invalid(format!(
            "dataset format version {version} is not supported (this build reads {DATASET_FORMAT_VERSION})"
        )));
    }
    let tensor = |name: &str, dtype: Dtype| {
        let t = st
            .tensor(name)
            .map_err(|_| invalid(format!("tensor `{name}` is missing")))?;
        if t.dtype() != dtype {
            return Err(invalid(format!(
                "tensor `{name}` is {:?}, expected {dtype:?}",
                t.dtype()
            )));
        }
        Ok(t)
    };
    let depth = tensor("depth_mm", Dtype::U16)?;
    let goal = tensor("goal", Dtype::F32)?;
    let wps = tensor("waypoints", Dtype::F32)?;
    let (ds, gs, ws) = (depth.shape(), goal.shape(), wps.shape());
    let n = gs.first().copied().unwrap_or(0);
    if ds.len() != 3 || ds[0] != n || gs != [n, 2] || ws != [n, CHUNK_LEN, 2] {
        return Err(invalid(format!(
            "shapes disagree: depth_mm {ds:?}, goal {gs:?}, waypoints {ws:?} (expected [N, H, W], [N, 2], [N, {CHUNK_LEN}, 2])"
        )));
    }
    let f32s = |b: &[u8]| -> Vec<f32> {
        b.chunks_exact(4)
            .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
            .collect()
    };
    let goals = f32s(goal.data());
    let flat = f32s(wps.data());
    if !goals.iter().chain(&flat).all(|v| v.is_finite()) {
        return Err(invalid("goal or waypoints hold non-finite numbers".into()));
    }
    let (height, width) = (u32::try_from(ds[1]), u32::try_from(ds[2]));
    let (Ok(height), Ok(width)) = (height, width) else {
        return Err(invalid(format!(
            "depth images of {} x {} are too large",
            ds[2], ds[1]
        )));
    };
    Ok(Dataset {
        width,
        height,
        depth_mm: depth
            .data()
            .chunks_exact(2)
            .map(|c| u16::from_le_bytes([c[0], c[1]]))
            .collect(),
        goals: goals.chunks_exact(2).map(|c| [c[0], c[1]]).collect(),
        waypoints: flat
            .chunks_exact(CHUNK_LEN * 2)
            .map(|c| {
                let mut wp = [[0.0f32; 2]; CHUNK_LEN];
                for (k, dst) in wp.iter_mut().enumerate() {
                    *dst = [c[2 * k], c[2 * k + 1]];
                }
                wp
            })
            .collect(),
        config: meta.get("config").cloned().unwrap_or_default(),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn small() -> DatasetConfig {
        DatasetConfig {
            max_scenes: Some(2),
            episodes_per_scene: 2,
            seed: 3,
            ..DatasetConfig::default()
        }
    }

    #[test]
    fn generation_is_seeded_and_labels_lead_along_the_expert_path() {
        let a = generate(&small()).unwrap();
        assert!(a.len() > 10, "only {} samples", a.len());
        assert_eq!(a, generate(&small()).unwrap());
        let other = generate(&DatasetConfig { seed: 4, ..small() }).unwrap();
        assert_ne!(a.goals, other.goals);
        for wp in &a.waypoints {
            // The first waypoint is near the robot and the chunk heads forwards on average:
            // the pose's heading is the path tangent plus noise.
            assert!(wp[0][0].hypot(wp[0][1]) < 0.5, "{:?}", wp[0]);
            let steps: f32 = wp
                .windows(2)
                .map(|s| (s[1][0] - s[0][0]).hypot(s[1][1] - s[0][1]))
                .sum();
            assert!(steps <= 0.1 * CHUNK_LEN as f32 + 1e-3);
        }
        let forward = a
            .waypoints
            .iter()
            .filter(|wp| wp[CHUNK_LEN - 1][0] > 0.0)
            .count();
        assert!(
            forward * 10 > a.len() * 7,
            "{forward} of {} labels lead forwards",
            a.len()
        );
        let seen = a.depth_mm.iter().filter(|&&d| d > 0).count();
        assert!(seen * 2 > a.depth_mm.len(), "most pixels see something");
    }

    #[test]
    fn files_round_trip_and_bad_files_are_clear_errors() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("data.safetensors");
        let data = generate(&DatasetConfig {
            max_scenes: Some(1),
            ..small()
        })
        .unwrap();
        save(&data, &path).unwrap();
        assert!(!path.with_extension("tmp").exists());
        assert_eq!(load(&path).unwrap(), data);
        let bytes = std::fs::read(&path).unwrap();
        for cut in [0, 7, 100, bytes.len() / 2, bytes.len() - 1] {
            std::fs::write(&path, &bytes[..cut]).unwrap();
            assert!(
                matches!(load(&path), Err(DatasetError::NotSafetensors { .. })),
                "cut {cut}"
            );
        }
        std::fs::write(&path, b"{\"not\": \"safetensors\"}").unwrap();
        assert!(load(&path).is_err());
        let foreign = safetensors::serialize(
            [(
                "x",
                TensorView::new(Dtype::F32, vec![1], &[0u8; 4]).unwrap(),
            )],
            None,
        )
        .unwrap();
        std::fs::write(&path, foreign).unwrap();
        assert!(
            load(&path)
                .unwrap_err()
                .to_string()
                .contains("not an xnavdp imitation dataset")
        );
        assert!(matches!(
            load(&dir.path().join("absent")),
            Err(DatasetError::Io { .. })
        ));
    }
}

//! The imitation dataset as the policy trains on it (issue 4, docs/METHOD.md, Imitation
//! pretraining): depth images, robot-frame goals and the expert's next 24 waypoints, plus scored
//! candidate chunks for the filtering score (NavDP's critic data), as a safetensors file that
//! training can reread (and PyTorch can open). The env crate generates it (`env/src/dataset.rs`).

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use safetensors::tensor::{Dtype, SafeTensors, TensorView};

/// Waypoints per label (docs/METHOD.md §1).
pub const CHUNK_LEN: usize = 24;
/// Scored candidate chunks per sample: the expert's and perturbed ones.
pub const SCORE_CANDIDATES: usize = 4;
/// The file format this build reads and writes (2 added the scored candidates).
pub const DATASET_FORMAT_VERSION: u32 = 2;
const FORMAT: &str = "xnavdp-imitation";

#[derive(Debug, thiserror::Error)]
pub enum DatasetError {
    #[error("cannot read or write {path}: {source}")]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("{path} is not a safetensors file: {reason}")]
    NotSafetensors { path: PathBuf, reason: String },
    #[error("{path}: {reason}")]
    Invalid { path: PathBuf, reason: String },
    #[error("cannot join datasets: {0}")]
    Join(String),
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
    /// Scored candidates per sample (M): [`SCORE_CANDIDATES`] in the expert data and the
    /// DAgger rounds, more in the data of a filtering-score fit (many policy samples per
    /// state).
    pub scored_per_sample: usize,
    /// M robot-frame chunks per sample, sample-major.
    pub candidates: Vec<[[f32; 2]; CHUNK_LEN]>,
    /// The filtering-score label of each candidate, same order.
    pub scores: Vec<f32>,
    /// The config that made it, as JSON.
    pub config: String,
}

impl Dataset {
    /// No samples yet, of `width` × `height` depth images, [`SCORE_CANDIDATES`] scored
    /// candidates each.
    pub fn new(width: u32, height: u32) -> Dataset {
        Dataset::with_scored(width, height, SCORE_CANDIDATES)
    }

    /// No samples yet, `scored_per_sample` scored candidates each.
    pub fn with_scored(width: u32, height: u32, scored_per_sample: usize) -> Dataset {
        Dataset {
            width,
            height,
            scored_per_sample,
            depth_mm: Vec::new(),
            goals: Vec::new(),
            waypoints: Vec::new(),
            candidates: Vec::new(),
            scores: Vec::new(),
            config: String::new(),
        }
    }

    pub fn len(&self) -> usize {
        self.goals.len()
    }

    pub fn is_empty(&self) -> bool {
        self.goals.is_empty()
    }

    /// Sample `i`'s scored candidates and their labels.
    pub fn scored(&self, i: usize) -> (&[[[f32; 2]; CHUNK_LEN]], &[f32]) {
        let m = self.scored_per_sample;
        let r = i * m..(i + 1) * m;
        (&self.candidates[r.clone()], &self.scores[r])
    }

    /// Appends every sample of `other`; the image size and candidates per sample must agree.
    pub fn extend(&mut self, other: Dataset) -> Result<(), DatasetError> {
        let shape = |d: &Dataset| (d.width, d.height, d.scored_per_sample);
        if shape(self) != shape(&other) {
            return Err(DatasetError::Join(format!(
                "{}x{} depth with {} scored candidates per sample against {}x{} with {}",
                self.width,
                self.height,
                self.scored_per_sample,
                other.width,
                other.height,
                other.scored_per_sample
            )));
        }
        self.depth_mm.extend(other.depth_mm);
        self.goals.extend(other.goals);
        self.waypoints.extend(other.waypoints);
        self.candidates.extend(other.candidates);
        self.scores.extend(other.scores);
        Ok(())
    }

    /// Appends one depth image given in metres (stored in millimetres, 0 = no reading).
    pub fn push_depth_m(&mut self, depth: &[f32]) {
        self.depth_mm.extend(
            depth
                .iter()
                .map(|&d| (d * 1000.0).round().clamp(0.0, 65535.0) as u16),
        );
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

fn bytes_of<T: Copy>(v: &[T], f: impl Fn(T) -> Vec<u8>) -> Vec<u8> {
    v.iter().flat_map(|&x| f(x)).collect()
}

/// Writes `PATH` atomically (via `PATH.tmp`): tensors `depth_mm` (U16, N×H×W), `goal`
/// (F32, N×2), `waypoints` (F32, N×24×2), `candidates` (F32, N×M×24×2) and `scores` (F32,
/// N×M) with M = [`Dataset::scored_per_sample`], the format and config in the metadata.
pub fn save(data: &Dataset, path: &Path) -> Result<(), DatasetError> {
    let n = data.len();
    let (h, w) = (data.height as usize, data.width as usize);
    let depth = bytes_of(&data.depth_mm, |d| d.to_le_bytes().to_vec());
    let goals = bytes_of(&data.goals, |g| {
        g.iter().flat_map(|v| v.to_le_bytes()).collect()
    });
    let chunk_bytes = |c: [[f32; 2]; CHUNK_LEN]| -> Vec<u8> {
        c.iter().flatten().flat_map(|v| v.to_le_bytes()).collect()
    };
    let wps = bytes_of(&data.waypoints, chunk_bytes);
    let cands = bytes_of(&data.candidates, chunk_bytes);
    let scores = bytes_of(&data.scores, |v| v.to_le_bytes().to_vec());
    let m = data.scored_per_sample;
    let invalid = |reason: String| DatasetError::Invalid {
        path: path.to_path_buf(),
        reason,
    };
    if data.candidates.len() != n * m || data.scores.len() != n * m {
        return Err(invalid(format!(
            "{} candidates and {} scores for {n} samples of {m}",
            data.candidates.len(),
            data.scores.len()
        )));
    }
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
        (
            "candidates",
            TensorView::new(Dtype::F32, vec![n, m, CHUNK_LEN, 2], &cands),
        ),
        ("scores", TensorView::new(Dtype::F32, vec![n, m], &scores)),
    ];
    let mut tensors = Vec::with_capacity(views.len());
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
    let cands = tensor("candidates", Dtype::F32)?;
    let scores = tensor("scores", Dtype::F32)?;
    let (ds, gs, ws) = (depth.shape(), goal.shape(), wps.shape());
    let (cs, ss) = (cands.shape(), scores.shape());
    let n = gs.first().copied().unwrap_or(0);
    let m = cs.get(1).copied().unwrap_or(0);
    if m == 0
        || ds.len() != 3
        || ds[0] != n
        || gs != [n, 2]
        || ws != [n, CHUNK_LEN, 2]
        || cs != [n, m, CHUNK_LEN, 2]
        || ss != [n, m]
    {
        return Err(invalid(format!(
            "shapes disagree: depth_mm {ds:?}, goal {gs:?}, waypoints {ws:?}, candidates {cs:?}, \
             scores {ss:?} (expected [N, H, W], [N, 2], [N, {CHUNK_LEN}, 2], [N, M, {CHUNK_LEN}, 2], [N, M] with M ≥ 1)"
        )));
    }
    let f32s = |b: &[u8]| -> Vec<f32> {
        b.chunks_exact(4)
            .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
            .collect()
    };
    let goals = f32s(goal.data());
    let flat = f32s(wps.data());
    let cand_flat = f32s(cands.data());
    let scores = f32s(scores.data());
    if !goals
        .iter()
        .chain(&flat)
        .chain(&cand_flat)
        .chain(&scores)
        .all(|v| v.is_finite())
    {
        return Err(invalid(
            "goal, waypoints, candidates or scores hold non-finite numbers".into(),
        ));
    }
    let chunks = |flat: &[f32]| -> Vec<[[f32; 2]; CHUNK_LEN]> {
        flat.chunks_exact(CHUNK_LEN * 2)
            .map(|c| {
                let mut wp = [[0.0f32; 2]; CHUNK_LEN];
                for (k, dst) in wp.iter_mut().enumerate() {
                    *dst = [c[2 * k], c[2 * k + 1]];
                }
                wp
            })
            .collect()
    };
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
        waypoints: chunks(&flat),
        scored_per_sample: m,
        candidates: chunks(&cand_flat),
        scores,
        config: meta.get("config").cloned().unwrap_or_default(),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn tiny() -> Dataset {
        Dataset {
            width: 3,
            height: 2,
            depth_mm: (0..12).map(|v| v * 400).collect(),
            goals: vec![[1.0, -2.0], [0.5, 0.25]],
            waypoints: vec![[[0.1, 0.0]; CHUNK_LEN], [[0.0, -0.1]; CHUNK_LEN]],
            scored_per_sample: SCORE_CANDIDATES,
            candidates: (0..2 * SCORE_CANDIDATES)
                .map(|i| [[0.1 * i as f32, -0.05]; CHUNK_LEN])
                .collect(),
            scores: (0..2 * SCORE_CANDIDATES).map(|i| i as f32 - 3.5).collect(),
            config: "{}".into(),
        }
    }

    #[test]
    fn files_round_trip_and_bad_files_are_clear_errors() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("data.safetensors");
        let data = tiny();
        save(&data, &path).unwrap();
        assert!(!path.with_extension("tmp").exists());
        assert_eq!(load(&path).unwrap(), data);
        let bytes = std::fs::read(&path).unwrap();
        for cut in [0, 7, bytes.len() / 2, bytes.len() - 1] {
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

    #[test]
    fn any_number_of_scored_candidates_round_trips_and_mixed_counts_do_not_join() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("scored.safetensors");
        let mut data = tiny();
        data.scored_per_sample = 2 * SCORE_CANDIDATES;
        data.goals.truncate(1);
        data.waypoints.truncate(1);
        data.depth_mm.truncate(6);
        save(&data, &path).unwrap();
        let back = load(&path).unwrap();
        assert_eq!(back, data);
        assert_eq!(back.scored(0).0.len(), 2 * SCORE_CANDIDATES);
        let err = tiny().extend(back).unwrap_err();
        assert!(err.to_string().contains("scored candidates"), "{err}");
        let mut short = tiny();
        short.scores.pop();
        assert!(
            save(&short, &path)
                .unwrap_err()
                .to_string()
                .contains("scores")
        );
        let mut twice = tiny();
        twice.extend(tiny()).unwrap();
        assert_eq!(twice.len(), 4);
        assert_eq!(twice.scored(3).1, tiny().scored(1).1);
    }
}

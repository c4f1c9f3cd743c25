//! The fixed train/test split (56/40 like GRScenes-100) and lookup of scenes by id or file.

use std::path::Path;

use serde::{Deserialize, Serialize};

use crate::SceneError;
use crate::files::{FileError, write_file};
use crate::generate::generate;
use crate::spec::{SCENE_FORMAT_VERSION, SceneKind, SceneSpec};

#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Split {
    Train,
    Test,
}

impl Split {
    pub fn as_str(self) -> &'static str {
        match self {
            Split::Train => "train",
            Split::Test => "test",
        }
    }

    /// Scene counts per kind: train 47 home + 9 commercial, test 20 + 20.
    pub fn counts(self) -> [(SceneKind, usize); 2] {
        match self {
            Split::Train => [(SceneKind::Home, 47), (SceneKind::Commercial, 9)],
            Split::Test => [(SceneKind::Home, 20), (SceneKind::Commercial, 20)],
        }
    }

    fn seed_base(self, kind: SceneKind) -> u64 {
        match (self, kind) {
            (Split::Train, SceneKind::Home) => 10_000,
            (Split::Train, _) => 20_000,
            (Split::Test, SceneKind::Home) => 30_000,
            (Split::Test, _) => 40_000,
        }
    }
}

impl std::str::FromStr for Split {
    type Err = String;
    fn from_str(s: &str) -> Result<Split, String> {
        match s {
            "train" => Ok(Split::Train),
            "test" => Ok(Split::Test),
            _ => Err(format!("unknown split `{s}` (expected train or test)")),
        }
    }
}

/// One scene of the split: its stable id and the generator inputs.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct SceneEntry {
    pub id: String,
    pub split: Split,
    pub kind: SceneKind,
    pub seed: u64,
}

impl SceneEntry {
    pub fn generate(&self) -> SceneSpec {
        generate(self.kind, self.seed, &self.id)
    }
}

/// All scenes of a split in id order.
pub fn entries(split: Split) -> Vec<SceneEntry> {
    split
        .counts()
        .into_iter()
        .flat_map(|(kind, n)| {
            (0..n).map(move |k| SceneEntry {
                id: format!("{}-{}-{k:03}", split.as_str(), kind),
                split,
                kind,
                seed: split.seed_base(kind) + k as u64,
            })
        })
        .collect()
}

/// Scene `k` of an endless order that alternates the kinds, each wrapping round on its
/// own: home 0, commercial 0, home 1, commercial 1, …; so any two neighbouring `k` cover
/// both kinds.
pub fn alternating(split: Split, k: u64) -> SceneEntry {
    let kind = if k.is_multiple_of(2) {
        SceneKind::Home
    } else {
        SceneKind::Commercial
    };
    let of_kind: Vec<SceneEntry> = entries(split)
        .into_iter()
        .filter(|e| e.kind == kind)
        .collect();
    of_kind[(k / 2) as usize % of_kind.len()].clone()
}

/// The entry for an id such as `test-commercial-007`.
pub fn entry(id: &str) -> Result<SceneEntry, SceneError> {
    let unknown = || SceneError::UnknownScene(id.to_string());
    let mut parts = id.splitn(3, '-');
    let (Some(split), Some(kind), Some(num)) = (parts.next(), parts.next(), parts.next()) else {
        return Err(unknown());
    };
    let split: Split = split.parse().map_err(|_| unknown())?;
    let kind = match kind {
        "home" => SceneKind::Home,
        "commercial" => SceneKind::Commercial,
        _ => return Err(unknown()),
    };
    let k: usize = match num.parse() {
        Ok(k) if num.len() == 3 => k,
        _ => return Err(unknown()),
    };
    let count = split
        .counts()
        .into_iter()
        .find(|(c, _)| *c == kind)
        .map_or(0, |(_, n)| n);
    if k >= count {
        return Err(unknown());
    }
    Ok(SceneEntry {
        id: id.to_string(),
        split,
        kind,
        seed: split.seed_base(kind) + k as u64,
    })
}

/// A scene from a split id (generated on the fly) or from a JSON file path.
pub fn resolve(id_or_file: &str) -> Result<SceneSpec, SceneError> {
    match entry(id_or_file) {
        Ok(e) => Ok(e.generate()),
        Err(_) if id_or_file.ends_with(".json") || Path::new(id_or_file).exists() => {
            SceneSpec::load(Path::new(id_or_file))
        }
        Err(e) => Err(e),
    }
}

/// Generates scenes in parallel, in the order given.
pub fn generate_all(entries: &[SceneEntry]) -> Vec<SceneSpec> {
    use rayon::prelude::*;
    entries.par_iter().map(SceneEntry::generate).collect()
}

/// Writes every scene of `splits` as `out/ID.json` and their index (id, split, kind, seed,
/// file) as `out/index.json`; returns the number of scenes.
pub fn write_all(out: &Path, splits: &[Split]) -> Result<usize, FileError> {
    let entries: Vec<SceneEntry> = splits.iter().flat_map(|&s| entries(s)).collect();
    let mut index = Vec::with_capacity(entries.len());
    for (entry, spec) in entries.iter().zip(generate_all(&entries)) {
        let file = format!("{}.json", entry.id);
        write_file(&out.join(&file), &spec.to_json())?;
        index.push(serde_json::json!({
            "id": entry.id,
            "split": entry.split,
            "kind": entry.kind,
            "seed": entry.seed,
            "file": file,
        }));
    }
    let index = serde_json::json!({ "format_version": SCENE_FORMAT_VERSION, "scenes": index });
    write_file(&out.join("index.json"), &format!("{index:#}"))?;
    Ok(entries.len())
}

//! The run folder: created once with its config and run id, locked by the one launcher that
//! runs it, and read by every process the launcher starts.

use std::fs::File;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::config::{Conditioning, TrainConfig};
use xnavdp_scenes::files::{FileError, write_file};

use crate::error::FleetError;

/// A run folder held by this launcher (the lock is released when it is dropped).
pub struct RunFolder {
    pub dir: PathBuf,
    pub config: TrainConfig,
    pub run_id: u64,
    /// Whether this launch continues an earlier one.
    pub resumed: bool,
    _lock: File,
}

#[derive(Serialize, Deserialize)]
struct RunInfo {
    run_id: u64,
}

impl RunFolder {
    /// A new run in `dir` with `config`: everything is checked (the config, the pretrained
    /// checkpoint every process will load) before the folder is made and written.
    pub fn create(dir: &Path, mut config: TrainConfig) -> Result<RunFolder, FleetError> {
        if dir.join("config.toml").exists() {
            return Err(FleetError::Exists(dir.into()));
        }
        config.validate()?;
        if !config.pretrained.exists() {
            return Err(FleetError::NoPretrained(config.pretrained));
        }
        config.pretrained = config
            .pretrained
            .canonicalize()
            .map_err(FileError::on("resolve", &config.pretrained))?;
        xnavdp_policy::load::load_policy(&config.pretrained).map_err(|source| {
            FleetError::Pretrained {
                path: config.pretrained.clone(),
                source,
            }
        })?;
        let logs = dir.join("logs");
        std::fs::create_dir_all(&logs).map_err(FileError::on("create", &logs))?;
        let lock = lock_run(dir)?;
        if dir.join("config.toml").exists() {
            return Err(FleetError::Raced(dir.into()));
        }
        if config.embodiment_conditioning == Conditioning::SoftPrompt {
            let start = start_checkpoint(dir, &config);
            xnavdp_policy::load::write_soft_prompt_variant(&config.pretrained, &start).map_err(
                |source| FleetError::Pretrained {
                    path: start.clone(),
                    source,
                },
            )?;
        }
        write_config(dir, &config)?;
        let run_id = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map_or(0, |d| d.as_nanos() as u64)
            ^ u64::from(std::process::id()) << 32;
        write_run_id(dir, run_id)?;
        Ok(RunFolder {
            dir: dir.into(),
            config,
            run_id,
            resumed: false,
            _lock: lock,
        })
    }

    /// The run in `dir`, to continue from its last checkpoint; a new budget (`updates`,
    /// `minutes`, counted from the run's start) replaces the stored one when either is given.
    pub fn resume(
        dir: &Path,
        updates: Option<u64>,
        minutes: Option<f64>,
    ) -> Result<RunFolder, FleetError> {
        let lock = lock_run(dir)?;
        let mut config = read_config(dir)?;
        config.validate()?;
        let run_id = read_run_id(dir)?;
        if !dir.join("checkpoints/latest.safetensors").exists() {
            return Err(FleetError::NothingToResume(dir.into()));
        }
        if updates.is_some() || minutes.is_some() {
            config.max_updates = updates;
            config.max_minutes = minutes;
            write_config(dir, &config)?;
        }
        Ok(RunFolder {
            dir: dir.into(),
            config,
            run_id,
            resumed: true,
            _lock: lock,
        })
    }

    pub fn metrics(&self) -> PathBuf {
        self.dir.join("metrics.jsonl")
    }

    pub fn plots(&self) -> PathBuf {
        self.dir.join("plots")
    }

    pub fn checkpoints(&self) -> PathBuf {
        self.dir.join("checkpoints")
    }
}

/// The run's `config.toml`, as every process reads it.
pub fn read_config(dir: &Path) -> Result<TrainConfig, FleetError> {
    let path = dir.join("config.toml");
    let text = std::fs::read_to_string(&path).map_err(FileError::on("read", &path))?;
    toml::from_str(&text).map_err(|source| FleetError::Config { path, source })
}

pub(crate) fn write_config(dir: &Path, config: &TrainConfig) -> Result<(), FleetError> {
    let text = toml::to_string(config).map_err(|e| FleetError::Encode("config", e.into()))?;
    Ok(write_file(&dir.join("config.toml"), &text)?)
}

/// Writes `run.json` (a new run's, or an actor host's copy of the run it joined).
pub(crate) fn write_run_id(dir: &Path, run_id: u64) -> Result<(), FleetError> {
    let info = serde_json::to_string(&RunInfo { run_id })
        .map_err(|e| FleetError::Encode("run id", e.into()))?;
    Ok(write_file(&dir.join("run.json"), &info)?)
}

/// The run id every process of the run shares (its iceoryx2 services carry it).
pub fn read_run_id(dir: &Path) -> Result<u64, FleetError> {
    let path = dir.join("run.json");
    let text = std::fs::read_to_string(&path).map_err(FileError::on("read", &path))?;
    let info: RunInfo =
        serde_json::from_str(&text).map_err(|source| FleetError::RunFile { path, source })?;
    Ok(info.run_id)
}

/// The checkpoint a run's processes load: the pretrained one, or for the soft-prompt
/// variant its conversion in the run folder (written when the run is created).
pub fn start_checkpoint(dir: &Path, config: &TrainConfig) -> PathBuf {
    match config.embodiment_conditioning {
        Conditioning::Film => config.pretrained.clone(),
        Conditioning::SoftPrompt => dir.join("start-soft-prompt.safetensors"),
    }
}

/// An advisory lock on the run folder, held by the launcher while it runs (and released by
/// the kernel when it dies): a second launcher on the same folder would start a second
/// fleet with the same run id.
fn lock_run(dir: &Path) -> Result<File, FleetError> {
    use std::io::Write;
    use std::os::fd::AsRawFd;
    let path = dir.join("launcher.lock");
    let mut file = std::fs::OpenOptions::new()
        .read(true)
        .write(true)
        .create(true)
        .truncate(false)
        .open(&path)
        .map_err(FileError::on("open", &path))?;
    // SAFETY: flock(2) on a descriptor this function owns.
    if unsafe { libc::flock(file.as_raw_fd(), libc::LOCK_EX | libc::LOCK_NB) } != 0 {
        let holder = std::fs::read_to_string(&path).unwrap_or_default();
        return Err(FleetError::InUse {
            dir: dir.into(),
            pid: holder.trim().to_string(),
        });
    }
    file.set_len(0)
        .and_then(|()| write!(file, "{}", std::process::id()))
        .map_err(FileError::on("write", &path))?;
    Ok(file)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn quick_from_repo() -> TrainConfig {
        let mut c = TrainConfig::preset("quick").unwrap();
        c.pretrained = Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("..")
            .join(crate::SHIPPED_CHECKPOINT);
        c
    }

    #[test]
    fn a_run_is_created_once_locked_once_and_resumed_only_with_a_checkpoint() {
        let tmp = tempfile::tempdir().unwrap();
        let dir = tmp.path().join("run");
        let run = RunFolder::create(&dir, quick_from_repo()).unwrap();
        assert!(run.config.pretrained.is_absolute());
        assert_eq!(read_run_id(&dir).unwrap(), run.run_id);
        assert_eq!(read_config(&dir).unwrap().actors, run.config.actors);
        // The folder is in use while this launcher holds it.
        match RunFolder::resume(&dir, None, None) {
            Err(FleetError::InUse { pid, .. }) => assert_eq!(pid, std::process::id().to_string()),
            other => panic!("expected InUse, got {:?}", other.err()),
        }
        drop(run);
        assert!(matches!(
            RunFolder::create(&dir, quick_from_repo()),
            Err(FleetError::Exists(_))
        ));
        assert!(matches!(
            RunFolder::resume(&dir, None, None),
            Err(FleetError::NothingToResume(_))
        ));
        std::fs::create_dir_all(dir.join("checkpoints")).unwrap();
        std::fs::write(dir.join("checkpoints/latest.safetensors"), b"").unwrap();
        let resumed = RunFolder::resume(&dir, Some(7), None).unwrap();
        assert!(resumed.resumed);
        assert_eq!(read_config(&dir).unwrap().max_updates, Some(7));
    }

    #[test]
    fn bad_folders_and_checkpoints_are_named_errors_that_write_nothing() {
        let tmp = tempfile::tempdir().unwrap();
        let mut c = quick_from_repo();
        c.pretrained = tmp.path().join("missing.safetensors");
        let dir = tmp.path().join("a");
        assert!(matches!(
            RunFolder::create(&dir, c.clone()),
            Err(FleetError::NoPretrained(_))
        ));
        let junk = tmp.path().join("junk.safetensors");
        std::fs::write(&junk, b"not a checkpoint").unwrap();
        c.pretrained = junk;
        assert!(matches!(
            RunFolder::create(&dir, c),
            Err(FleetError::Pretrained { .. })
        ));
        assert!(!dir.exists(), "a refused run leaves no folder");
        std::fs::create_dir_all(&dir).unwrap();
        std::fs::write(dir.join("config.toml"), "actors = \"two\"").unwrap();
        let e = read_config(&dir).unwrap_err();
        assert!(e.to_string().contains("not a valid run config"), "{e}");
        std::fs::write(dir.join("run.json"), "{").unwrap();
        assert!(matches!(read_run_id(&dir), Err(FleetError::RunFile { .. })));
    }
}

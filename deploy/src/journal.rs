//! The journal of an evaluation: one JSON line per finished scene × robot job, written as
//! each ends, so an evaluation stopped before its end (a kill included) continues without
//! running those jobs again (`xnavdp eval --resume`). Every job's episodes depend only on
//! the evaluation and the job (its envs' seed, a planner forked fresh), so the continued
//! evaluation reports what one run would have.
//!
//! The first line names the evaluation (its config, method and checkpoint hash); a journal
//! of another evaluation is refused. A last line cut short by a kill is dropped (and cut
//! from the file); any other line that does not parse is an error naming its number.

use std::fs::{File, OpenOptions};
use std::io::{Seek, SeekFrom, Write};
use std::path::{Path, PathBuf};
use std::sync::Mutex;

use serde::{Deserialize, Serialize};
use xnavdp_env::rollout::{EpisodeOutcome, EpisodeTrace};
use xnavdp_scenes::RobotId;
use xnavdp_scenes::split::SceneEntry;

use crate::eval::SceneEpisodes;

const FORMAT: &str = "xnavdp-eval-journal";
const VERSION: u32 = 1;

#[derive(Debug, thiserror::Error)]
pub enum JournalError {
    #[error("cannot {what} the evaluation journal {}", path.display())]
    Io {
        what: &'static str,
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error(
        "{} is the journal of another evaluation (it holds {found}, this one is {expected}): \
         run without --resume to start over",
        path.display()
    )]
    Foreign {
        path: PathBuf,
        expected: String,
        found: String,
    },
    #[error("{} line {line}: not a job of this evaluation: {why}", path.display())]
    Line {
        path: PathBuf,
        line: usize,
        why: String,
    },
}

impl JournalError {
    /// The error of an I/O call doing `what` on `path`, for `map_err`.
    fn io(what: &'static str, path: &Path) -> impl FnOnce(std::io::Error) -> JournalError {
        let path = path.to_path_buf();
        move |source| JournalError::Io { what, path, source }
    }
}

/// The first line: which evaluation the jobs belong to.
#[derive(Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct Header {
    format: String,
    version: u32,
    evaluation: serde_json::Value,
}

/// A finished job; `traces` only when the evaluation draws them (`--trace`).
#[derive(Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct Job {
    scene: String,
    robot: RobotId,
    outcomes: Vec<EpisodeOutcome>,
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    traces: Vec<EpisodeTrace>,
}

/// An open journal, appended to from the evaluation's threads.
pub struct Journal {
    path: PathBuf,
    file: Mutex<File>,
    /// Scene ids by the evaluation's scene index.
    scenes: Vec<String>,
    traces: bool,
}

impl Journal {
    /// A new journal at `path` for the evaluation `evaluation` on `scenes` (an old one is
    /// replaced); with `traces`, the jobs keep their episodes' traces.
    pub fn create(
        path: &Path,
        evaluation: &serde_json::Value,
        scenes: &[SceneEntry],
        traces: bool,
    ) -> Result<Journal, JournalError> {
        let io = |what| JournalError::io(what, path);
        let mut file = File::create(path).map_err(io("create"))?;
        let header = Header {
            format: FORMAT.into(),
            version: VERSION,
            evaluation: evaluation.clone(),
        };
        let line = serde_json::to_string(&header).map_err(|e| io("write")(e.into()))?;
        writeln!(file, "{line}").map_err(io("write"))?;
        Ok(Journal::open(path, file, scenes, traces))
    }

    /// The journal at `path` of the evaluation `evaluation`, to continue it: the jobs it
    /// holds, in the order they finished.
    pub fn resume(
        path: &Path,
        evaluation: &serde_json::Value,
        scenes: &[SceneEntry],
        traces: bool,
    ) -> Result<(Journal, Vec<SceneEpisodes>), JournalError> {
        let io = |what| JournalError::io(what, path);
        let text = std::fs::read_to_string(path).map_err(io("read"))?;
        let line_error = |line: usize, why: String| JournalError::Line {
            path: path.to_path_buf(),
            line,
            why,
        };
        let mut lines = text.split_inclusive('\n').enumerate().peekable();
        let (header, mut offset): (Header, usize) = match lines.next() {
            Some((_, l)) => (
                serde_json::from_str(l).map_err(|e| line_error(1, e.to_string()))?,
                l.len(),
            ),
            None => return Err(line_error(1, "the file is empty".into())),
        };
        if header.format != FORMAT || header.version != VERSION {
            return Err(line_error(
                1,
                format!("{} version {}", header.format, header.version),
            ));
        }
        if &header.evaluation != evaluation {
            return Err(JournalError::Foreign {
                path: path.to_path_buf(),
                expected: evaluation.to_string(),
                found: header.evaluation.to_string(),
            });
        }
        let mut jobs = Vec::new();
        // Bytes of whole lines: what a kill left half-written after them is cut.
        let mut whole = text.len();
        while let Some((i, line)) = lines.next() {
            offset += line.len();
            let last = lines.peek().is_none();
            let job: Job = match serde_json::from_str(line) {
                Ok(job) => job,
                Err(_) if last && !line.ends_with('\n') => {
                    whole = offset - line.len();
                    break;
                }
                Err(e) => return Err(line_error(i + 1, e.to_string())),
            };
            let scene = scenes
                .iter()
                .position(|s| s.id == job.scene)
                .ok_or_else(|| line_error(i + 1, format!("no scene {}", job.scene)))?;
            let mut outcomes = job.outcomes;
            if traces {
                if job.traces.len() != outcomes.len() {
                    return Err(line_error(i + 1, "its episodes have no traces".into()));
                }
                for (o, t) in outcomes.iter_mut().zip(job.traces) {
                    o.trace = t;
                }
            }
            jobs.push(SceneEpisodes {
                scene,
                robot: job.robot,
                outcomes,
            });
        }
        let mut file = OpenOptions::new()
            .write(true)
            .open(path)
            .map_err(io("open"))?;
        file.set_len(whole as u64).map_err(io("cut"))?;
        file.seek(SeekFrom::End(0)).map_err(io("open"))?;
        // A whole record whose newline the kill cut off.
        if !text[..whole].ends_with('\n') {
            file.write_all(b"\n").map_err(io("append to"))?;
        }
        Ok((Journal::open(path, file, scenes, traces), jobs))
    }

    fn open(path: &Path, file: File, scenes: &[SceneEntry], traces: bool) -> Journal {
        Journal {
            path: path.to_path_buf(),
            file: Mutex::new(file),
            scenes: scenes.iter().map(|s| s.id.clone()).collect(),
            traces,
        }
    }

    /// Appends a finished job as one line, in one write.
    pub fn record(&self, job: &SceneEpisodes) -> Result<(), JournalError> {
        let record = Job {
            scene: self.scenes[job.scene].clone(),
            robot: job.robot,
            outcomes: job.outcomes.clone(),
            traces: if self.traces {
                job.outcomes.iter().map(|o| o.trace.clone()).collect()
            } else {
                Vec::new()
            },
        };
        let io = || JournalError::io("append to", &self.path);
        let mut line = serde_json::to_string(&record).map_err(|e| io()(e.into()))?;
        line.push('\n');
        let mut file = self.file.lock().unwrap_or_else(|e| e.into_inner());
        file.write_all(line.as_bytes()).map_err(io())
    }
}

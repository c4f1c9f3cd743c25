//! `eval --trace DIR`: a top-down picture of every evaluated episode.

use std::path::{Path, PathBuf};

use xnavdp_scenes::files::FileError;
use xnavdp_scenes::render::{Overlay, render};
use xnavdp_scenes::split::SceneEntry;
use xnavdp_scenes::{RobotBody, RobotMap, SceneError};

use crate::eval::SceneEpisodes;

#[derive(Debug, thiserror::Error)]
pub enum TraceError {
    #[error(transparent)]
    File(#[from] FileError),
    #[error(transparent)]
    Image(#[from] SceneError),
}

/// Writes `DIR/SCENE-ROBOT-EPISODE-CAUSE.png` for every episode: the robot's free space, the
/// path it drove, every committed chunk, collisions and the goal; the name ends with the
/// end cause. An earlier picture of the same episode (perhaps with another cause) is
/// replaced. Returns how many were written.
pub fn write_traces(
    dir: &Path,
    scenes: &[SceneEntry],
    episodes: &[SceneEpisodes],
) -> Result<usize, TraceError> {
    let earlier: Vec<PathBuf> = std::fs::read_dir(dir)
        .map_err(FileError::on("read", dir))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.extension().is_some_and(|x| x == "png"))
        .collect();
    let mut written = 0;
    for e in episodes {
        let spec = scenes[e.scene].generate();
        let map = RobotMap::build(&spec, RobotBody::of(e.robot));
        for (i, o) in e.outcomes.iter().enumerate() {
            let cause = match (o.success, o.termination) {
                (true, _) => "success".to_string(),
                (false, Some(t)) => format!("{t:?}").to_lowercase(),
                (false, None) => "none".to_string(),
            };
            let overlay = Overlay {
                map: Some(&map),
                path: Some(&o.trace.path),
                chunks: &o.trace.chunks,
                marks: &o.trace.collisions,
                goal: Some(o.episode.goal),
            };
            let prefix = format!("{}-{}-{i}-", spec.id, e.robot);
            for stale in earlier.iter().filter(|p| {
                p.file_name()
                    .and_then(|n| n.to_str())
                    .is_some_and(|n| n.starts_with(&prefix))
            }) {
                std::fs::remove_file(stale).map_err(FileError::on("remove", stale))?;
            }
            render(&spec, overlay, 20.0).write_png(&dir.join(format!("{prefix}{cause}.png")))?;
            written += 1;
        }
    }
    Ok(written)
}

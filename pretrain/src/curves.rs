//! The run's curves, drawn from its CSVs so a resumed run plots its whole history:
//! `OUT.loss.png` (the denoising and score losses per step) and `OUT.rounds.png` (the
//! held-out and rollout success rates per round).

use std::path::{Path, PathBuf};

use xnavdp_plots::{Axis, Figure, Series};
use xnavdp_scenes::files::FileError;

use crate::error::RunError;
use crate::files::{RunFiles, rounds_column};

/// The rows of a CSV after its header; a field that is not a number is a gap.
fn read_csv(path: &Path) -> Result<Vec<Vec<f32>>, RunError> {
    let text = std::fs::read_to_string(path).map_err(FileError::on("read", path))?;
    Ok(text
        .lines()
        .skip(1)
        .map(|l| {
            l.split(',')
                .map(|v| v.parse().unwrap_or(f32::NAN))
                .collect()
        })
        .collect())
}

fn column(rows: &[Vec<f32>], i: usize) -> Vec<f32> {
    rows.iter()
        .map(|r| r.get(i).copied().unwrap_or(f32::NAN))
        .collect()
}

pub fn write_plots(files: &RunFiles) -> Result<Vec<PathBuf>, RunError> {
    let losses = read_csv(&files.losses())?;
    let rounds = read_csv(&files.rounds())?;
    let (denoise, score) = (column(&losses, 1), column(&losses, 2));
    let (heldout, rollout) = (
        column(&rounds, rounds_column("heldout_sr")),
        column(&rounds, rounds_column("rollout_sr")),
    );
    let figures = [
        (
            files.out.with_extension("loss.png"),
            Figure {
                title: "Pretraining losses",
                x_label: "step",
                y_label: "loss",
                x0: 0.0,
                axis: Axis::Log,
                series: vec![
                    Series {
                        name: "denoising (ε-prediction MSE)",
                        values: &denoise,
                    },
                    Series {
                        name: "filtering score",
                        values: &score,
                    },
                ],
            },
        ),
        (
            files.out.with_extension("rounds.png"),
            Figure {
                title: "Success rate after each DAgger round",
                x_label: "round",
                y_label: "success rate",
                x0: 0.0,
                axis: Axis::Linear,
                series: vec![
                    Series {
                        name: "held-out scenes",
                        values: &heldout,
                    },
                    Series {
                        name: "the round's rollouts",
                        values: &rollout,
                    },
                ],
            },
        ),
    ];
    let mut written = Vec::new();
    for (path, figure) in &figures {
        figure
            .write_png(path)
            .map_err(|e| RunError::Plot(Box::new(e)))?;
        written.push(path.clone());
    }
    Ok(written)
}

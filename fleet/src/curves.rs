//! The run's training curves: metrics.jsonl read back as [`RoundMetrics`], one PNG per
//! figure in `plots/`.

use std::path::{Path, PathBuf};

use xnavdp_learner::process::RoundMetrics;
use xnavdp_plots::{Axis, Figure, PlotError, Series};
use xnavdp_scenes::files::FileError;

use crate::error::FleetError;

/// Every round of `path`. A last line that does not parse is a round the learner was
/// writing when the run stopped and is left out; any other line that does not parse is an
/// error naming it.
pub fn read_metrics(path: &Path) -> Result<Vec<RoundMetrics>, FleetError> {
    let text = std::fs::read_to_string(path).map_err(FileError::on("read", path))?;
    let lines: Vec<&str> = text.lines().filter(|l| !l.trim().is_empty()).collect();
    let mut rows = Vec::with_capacity(lines.len());
    for (i, line) in lines.iter().enumerate() {
        match serde_json::from_str(line) {
            Ok(row) => rows.push(row),
            Err(_) if i + 1 == lines.len() => {}
            Err(source) => {
                return Err(FleetError::Metrics {
                    path: path.to_path_buf(),
                    line: i + 1,
                    source,
                });
            }
        }
    }
    Ok(rows)
}

/// The success rate of the episodes that ended in each window of `window` rounds, from
/// cumulative (episodes, successes) counters; NaN where none ended.
fn windowed_rate(counts: &[(u64, u64)], window: usize) -> Vec<f32> {
    (0..counts.len())
        .map(|i| {
            let (e0, s0) = counts[i.saturating_sub(window)];
            let (e1, s1) = counts[i];
            if e1 > e0 {
                (s1.saturating_sub(s0)) as f32 / (e1 - e0) as f32
            } else {
                f32::NAN
            }
        })
        .collect()
}

/// The training curves of `rows` as PNGs in `out` (critic loss, actor loss with the
/// anchor's share, λ, success rates, Q statistics, the share of candidates behind the
/// robot, their path length); returns their paths.
pub fn write_training_plots(rows: &[RoundMetrics], out: &Path) -> Result<Vec<PathBuf>, FleetError> {
    std::fs::create_dir_all(out).map_err(FileError::on("create", out))?;
    let nan = f32::NAN;
    let critic = |f: fn(&xnavdp_learner::critic_update::TdStats) -> f64| -> Vec<f32> {
        rows.iter()
            .map(|r| r.critic.as_ref().map_or(nan, |c| f(c) as f32))
            .collect()
    };
    let actor = |f: fn(&xnavdp_learner::gqrm::ActorStats) -> f64| -> Vec<f32> {
        rows.iter()
            .map(|r| r.actor.as_ref().map_or(nan, |a| f(a) as f32))
            .collect()
    };
    let eval = windowed_rate(
        &rows
            .iter()
            .map(|r| (r.eval_episodes, r.eval_successes))
            .collect::<Vec<_>>(),
        10,
    );
    let train = windowed_rate(
        &rows
            .iter()
            .map(|r| (r.episodes, r.successes))
            .collect::<Vec<_>>(),
        10,
    );
    let x0 = rows.first().map_or(1.0, |r| r.round as f64);
    type Spec = (
        &'static str,
        &'static str,
        &'static str,
        Axis,
        Vec<(&'static str, Vec<f32>)>,
    );
    let figures: [Spec; 7] = [
        (
            "critic_loss",
            "Critic TD loss",
            "loss",
            Axis::Log,
            vec![("TD loss (mean of the twin critics)", critic(|c| c.loss))],
        ),
        (
            "actor_loss",
            "Actor update loss",
            "loss",
            Axis::Log,
            vec![
                ("weighted denoising loss + anchor", actor(|a| a.loss)),
                ("anchor term", actor(|a| a.anchor)),
            ],
        ),
        (
            "temperature",
            "GQRM temperature λ",
            "λ",
            Axis::Log,
            vec![("λ", actor(|a| a.temperature))],
        ),
        (
            "success",
            "Success rate over the last 10 rounds",
            "success rate",
            Axis::Linear,
            vec![("evaluation episodes", eval), ("training episodes", train)],
        ),
        (
            "q",
            "Critic values",
            "Q",
            Axis::Linear,
            vec![
                ("replay minibatch Q", critic(|c| c.q)),
                ("candidates' mean score", actor(|a| a.q_mean)),
                ("within-group spread", actor(|a| a.q_spread)),
                ("best minus mean", actor(|a| a.q_best_gap)),
            ],
        ),
        (
            "behind",
            "Candidates ending behind the robot",
            "share",
            Axis::Linear,
            vec![
                ("all candidates", actor(|a| a.backward_all)),
                ("weighted (kept)", actor(|a| a.backward_kept)),
            ],
        ),
        (
            "length",
            "Candidates' path length",
            "metres",
            Axis::Linear,
            vec![
                ("all candidates", actor(|a| a.length_all)),
                ("weighted (kept)", actor(|a| a.length_kept)),
            ],
        ),
    ];
    let mut written = Vec::new();
    for (file, title, y_label, axis, series) in &figures {
        let path = out.join(format!("{file}.png"));
        Figure {
            title,
            x_label: "round",
            y_label,
            x0,
            axis: *axis,
            series: series
                .iter()
                .map(|(name, values)| Series { name, values })
                .collect(),
        }
        .write_png(&path)
        .map_err(|e: PlotError| FleetError::Plot(Box::new(e)))?;
        written.push(path);
    }
    Ok(written)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn metrics_read_back_typed_and_an_unfinished_last_line_is_left_out() {
        let tmp = tempfile::tempdir().unwrap();
        let path = tmp.path().join("metrics.jsonl");
        let full = RoundMetrics {
            round: 1,
            updates: 8,
            eval_episodes: 2,
            eval_successes: 1,
            ..RoundMetrics::default()
        };
        let text = format!(
            "{}\n{{\"round\": 2, \"critic\": {{\"loss\": 0.5}}}}\n{{\"round\": 3, \"upd",
            serde_json::to_string(&full).unwrap()
        );
        std::fs::write(&path, text).unwrap();
        let rows = read_metrics(&path).unwrap();
        assert_eq!(rows.len(), 2);
        assert_eq!(rows[0], full);
        assert_eq!(rows[1].round, 2);
        assert_eq!(rows[1].critic.unwrap().loss, 0.5, "older lines lack fields");

        std::fs::write(&path, "{\"round\": 1}\nnot json\n{\"round\": 3}\n").unwrap();
        let err = read_metrics(&path).unwrap_err();
        assert!(matches!(err, FleetError::Metrics { line: 2, .. }), "{err}");
        assert!(matches!(
            read_metrics(&tmp.path().join("none.jsonl")),
            Err(FleetError::File(_))
        ));
    }

    #[test]
    fn every_figure_is_written_and_windows_count_only_new_episodes() {
        assert_eq!(
            windowed_rate(&[(0, 0), (2, 1), (2, 1), (6, 4)], 1)
                .iter()
                .map(|v| if v.is_nan() { -1.0 } else { *v })
                .collect::<Vec<_>>(),
            vec![-1.0, 0.5, -1.0, 0.75]
        );
        let tmp = tempfile::tempdir().unwrap();
        let rows: Vec<RoundMetrics> = (1..=30)
            .map(|round| RoundMetrics {
                round,
                episodes: round,
                successes: round / 2,
                ..RoundMetrics::default()
            })
            .collect();
        let written = write_training_plots(&rows, &tmp.path().join("plots")).unwrap();
        assert_eq!(written.len(), 7);
        assert!(written.iter().all(|p| p.exists()));
    }
}

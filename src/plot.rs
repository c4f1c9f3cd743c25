//! Curves as PNG, drawn on the scenes crate's raster: one coloured polyline per series
//! against its index, a log or linear y axis with grey grid lines, and the axis range
//! written at the left edge in a small built-in digit font. Also the training curves of a
//! run folder, from its metrics.jsonl.

use std::path::{Path, PathBuf};

use anyhow::{Context, Result};
use xnavdp_scenes::SceneError;
use xnavdp_scenes::render::TopDownImage;

const WIDTH: u32 = 800;
const HEIGHT: u32 = 400;
const MARGIN: f64 = 24.0;

/// One curve: its value at every step and an RGB colour. Non-finite values are gaps.
pub struct Series<'a> {
    pub values: &'a [f32],
    pub color: [u8; 3],
}

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Axis {
    /// log10 y; non-positive values are gaps; a grid line at every power of ten.
    Log,
    /// Linear y; grid lines at the quarters of the range, a darker one at zero.
    Linear,
}

/// Loss curves: [`write_curves_png`] on a log axis.
pub fn write_loss_png(path: &Path, series: &[Series<'_>]) -> Result<(), SceneError> {
    write_curves_png(path, series, Axis::Log)
}

/// Plots every series against its step index on a shared y axis. Each series is smoothed
/// with a centred running mean over 1 % of its length so the trend shows through noise.
pub fn write_curves_png(path: &Path, series: &[Series<'_>], axis: Axis) -> Result<(), SceneError> {
    let mut img = TopDownImage {
        width: WIDTH,
        height: HEIGHT,
        rgb: vec![255; (WIDTH * HEIGHT * 3) as usize],
    };
    let shown = |v: f64| v.is_finite() && (axis == Axis::Linear || v > 0.0);
    let map = |v: f64| if axis == Axis::Log { v.log10() } else { v };
    let smoothed: Vec<Vec<f64>> = series.iter().map(|s| smooth(s.values)).collect();
    let (lo, hi) = smoothed
        .iter()
        .flatten()
        .copied()
        .filter(|&v| shown(v))
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), v| {
            (lo.min(map(v)), hi.max(map(v)))
        });
    if !lo.is_finite() {
        return img.write_png(path);
    }
    let (lo, hi) = match axis {
        Axis::Log => (lo.floor(), hi.ceil().max(lo.floor() + 1.0)),
        Axis::Linear if hi - lo < 1e-9 => (lo - 0.5, hi + 0.5),
        Axis::Linear => (lo - 0.05 * (hi - lo), hi + 0.05 * (hi - lo)),
    };
    let steps = series
        .iter()
        .map(|s| s.values.len())
        .max()
        .unwrap_or(1)
        .max(2);
    let plot_h = f64::from(HEIGHT) - 2.0 * MARGIN;
    let to_px = |i: usize, y: f64| -> (f64, f64) {
        let x = MARGIN + (f64::from(WIDTH) - 2.0 * MARGIN) * i as f64 / (steps - 1) as f64;
        (
            x,
            f64::from(HEIGHT) - MARGIN - plot_h * (y - lo) / (hi - lo),
        )
    };
    let mut grid = |y: f64, color: [u8; 3]| {
        let (_, py) = to_px(0, y);
        for x in MARGIN as u32..WIDTH - MARGIN as u32 {
            img.put(x, py.round() as u32, color);
        }
    };
    match axis {
        Axis::Log => {
            let mut decade = lo;
            while decade <= hi {
                grid(decade, [200, 200, 200]);
                decade += 1.0;
            }
        }
        Axis::Linear => {
            for q in 0..=4 {
                grid(lo + (hi - lo) * f64::from(q) / 4.0, [225, 225, 225]);
            }
            if lo < 0.0 && hi > 0.0 {
                grid(0.0, [150, 150, 150]);
            }
        }
    }
    let unmap = |y: f64| if axis == Axis::Log { 10f64.powf(y) } else { y };
    text(&mut img, 2, 2, &label(unmap(hi)), [90, 90, 90]);
    text(&mut img, 2, HEIGHT - 12, &label(unmap(lo)), [90, 90, 90]);
    text(
        &mut img,
        WIDTH - 60,
        HEIGHT - 12,
        &(steps - 1).to_string(),
        [90, 90, 90],
    );
    for (s, values) in series.iter().zip(&smoothed) {
        let mut last: Option<(f64, f64)> = None;
        for (i, &v) in values.iter().enumerate() {
            if !shown(v) {
                last = None;
                continue;
            }
            let p = to_px(i, map(v));
            if let Some(q) = last {
                line(&mut img, q, p, s.color);
            }
            last = Some(p);
        }
    }
    img.write_png(path)
}

fn label(v: f64) -> String {
    if v != 0.0 && (v.abs() < 1e-2 || v.abs() >= 1e4) {
        format!("{v:.1e}")
    } else {
        format!("{v:.3}")
    }
}

/// 3 × 5 glyphs (rows top to bottom, 3 bits each) of the characters axis labels use.
fn glyph(c: char) -> Option<[u8; 5]> {
    Some(match c {
        '0' => [7, 5, 5, 5, 7],
        '1' => [2, 6, 2, 2, 7],
        '2' => [7, 1, 7, 4, 7],
        '3' => [7, 1, 7, 1, 7],
        '4' => [5, 5, 7, 1, 1],
        '5' => [7, 4, 7, 1, 7],
        '6' => [7, 4, 7, 5, 7],
        '7' => [7, 1, 1, 1, 1],
        '8' => [7, 5, 7, 5, 7],
        '9' => [7, 5, 7, 1, 7],
        '.' => [0, 0, 0, 0, 2],
        '-' => [0, 0, 7, 0, 0],
        'e' => [0, 7, 7, 4, 7],
        _ => return None,
    })
}

/// Writes `s` at (x, y) with every glyph pixel as a 2 × 2 block.
fn text(img: &mut TopDownImage, x: u32, y: u32, s: &str, color: [u8; 3]) {
    for (n, c) in s.chars().enumerate() {
        let Some(rows) = glyph(c) else { continue };
        let x0 = x + 8 * n as u32;
        for (r, bits) in rows.iter().enumerate() {
            for col in 0..3u32 {
                if bits & (4 >> col) != 0 {
                    for (dx, dy) in [(0, 0), (1, 0), (0, 1), (1, 1)] {
                        img.put(x0 + 2 * col + dx, y + 2 * r as u32 + dy, color);
                    }
                }
            }
        }
    }
}

fn smooth(values: &[f32]) -> Vec<f64> {
    let half = values.len() / 200;
    (0..values.len())
        .map(|i| {
            let (a, b) = (i.saturating_sub(half), (i + half + 1).min(values.len()));
            let window = values[a..b].iter().filter(|v| v.is_finite());
            let n = window.clone().count();
            if n == 0 || !values[i].is_finite() {
                f64::NAN
            } else {
                window.map(|&v| f64::from(v)).sum::<f64>() / n as f64
            }
        })
        .collect()
}

fn line(img: &mut TopDownImage, a: (f64, f64), b: (f64, f64), color: [u8; 3]) {
    let n = (b.0 - a.0).abs().max((b.1 - a.1).abs()).ceil().max(1.0) as usize;
    for k in 0..=n {
        let t = k as f64 / n as f64;
        let (x, y) = (a.0 + (b.0 - a.0) * t, a.1 + (b.1 - a.1) * t);
        if x >= 0.0 && y >= 0.0 {
            img.put(x.round() as u32, y.round() as u32, color);
        }
    }
}

const BLUE: [u8; 3] = [31, 119, 180];
const ORANGE: [u8; 3] = [255, 127, 14];
const GREEN: [u8; 3] = [44, 160, 44];
const RED: [u8; 3] = [214, 39, 40];

/// The success rate of the episodes that ended in each window of `window` rounds, from
/// cumulative (episodes, successes) counters; NaN where none ended.
fn windowed_rate(episodes: &[f32], successes: &[f32], window: usize) -> Vec<f32> {
    (0..episodes.len())
        .map(|i| {
            let j = i.saturating_sub(window);
            let de = episodes[i] - episodes[j];
            if de > 0.0 {
                (successes[i] - successes[j]) / de
            } else {
                f32::NAN
            }
        })
        .collect()
}

/// The training curves of a run (`metrics.jsonl`) as PNGs in `out`; returns their paths.
/// critic_loss (log), actor_loss (log), temperature (log), success (linear: evaluation
/// episodes blue, training episodes orange, over windows of 10 rounds) and q (linear:
/// replay Q blue, candidates' mean green, within-group spread orange, best-minus-mean red)
/// and behind (linear: the share of candidates ending behind the robot, all blue, weighted
/// orange) and length (linear: the candidates' mean path length in metres, all blue,
/// weighted orange).
pub fn write_training_plots(metrics: &Path, out: &Path) -> Result<Vec<PathBuf>> {
    let text = std::fs::read_to_string(metrics)
        .with_context(|| format!("cannot read {}", metrics.display()))?;
    let rows: Vec<serde_json::Value> = text
        .lines()
        .filter_map(|l| serde_json::from_str(l).ok())
        .collect();
    let col = |path: &[&str]| -> Vec<f32> {
        rows.iter()
            .map(|r| {
                path.iter()
                    .fold(r, |v, k| &v[*k])
                    .as_f64()
                    .map_or(f32::NAN, |x| x as f32)
            })
            .collect()
    };
    std::fs::create_dir_all(out).with_context(|| format!("cannot create {}", out.display()))?;
    let eval = windowed_rate(&col(&["eval_episodes"]), &col(&["eval_successes"]), 10);
    let train = windowed_rate(&col(&["episodes"]), &col(&["successes"]), 10);
    type Curve = (Vec<f32>, [u8; 3]);
    let plots: Vec<(&str, Axis, Vec<Curve>)> = vec![
        (
            "critic_loss",
            Axis::Log,
            vec![(col(&["critic", "loss"]), BLUE)],
        ),
        (
            "actor_loss",
            Axis::Log,
            vec![
                (col(&["actor", "loss"]), BLUE),
                (col(&["actor", "anchor"]), ORANGE),
            ],
        ),
        (
            "temperature",
            Axis::Log,
            vec![(col(&["actor", "temperature"]), BLUE)],
        ),
        ("success", Axis::Linear, vec![(eval, BLUE), (train, ORANGE)]),
        (
            "q",
            Axis::Linear,
            vec![
                (col(&["critic", "q"]), BLUE),
                (col(&["actor", "q_mean"]), GREEN),
                (col(&["actor", "q_spread"]), ORANGE),
                (col(&["actor", "q_best_gap"]), RED),
            ],
        ),
        (
            "behind",
            Axis::Linear,
            vec![
                (col(&["actor", "backward_all"]), BLUE),
                (col(&["actor", "backward_kept"]), ORANGE),
            ],
        ),
        (
            "length",
            Axis::Linear,
            vec![
                (col(&["actor", "length_all"]), BLUE),
                (col(&["actor", "length_kept"]), ORANGE),
            ],
        ),
    ];
    let mut written = Vec::new();
    for (name, axis, curves) in &plots {
        let series: Vec<Series<'_>> = curves
            .iter()
            .map(|(values, color)| Series {
                values,
                color: *color,
            })
            .collect();
        let path = out.join(format!("{name}.png"));
        write_curves_png(&path, &series, *axis)?;
        written.push(path);
    }
    Ok(written)
}

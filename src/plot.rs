//! Loss curves as PNG: log-scale y with a grey line at every power of ten, one coloured
//! polyline per series, drawn on the scenes crate's raster.

use std::path::Path;

use xnavdp_scenes::SceneError;
use xnavdp_scenes::render::TopDownImage;

const WIDTH: u32 = 800;
const HEIGHT: u32 = 400;
const MARGIN: f64 = 20.0;

/// One curve: its value at every step and an RGB colour.
pub struct Series<'a> {
    pub values: &'a [f32],
    pub color: [u8; 3],
}

/// Plots every series against its step index with a shared log y axis. Non-positive or
/// non-finite values are skipped. Each series is smoothed with a centred running mean over
/// 1 % of its length so the trend shows through minibatch noise.
pub fn write_loss_png(path: &Path, series: &[Series<'_>]) -> Result<(), SceneError> {
    let mut img = TopDownImage {
        width: WIDTH,
        height: HEIGHT,
        rgb: vec![255; (WIDTH * HEIGHT * 3) as usize],
    };
    let smoothed: Vec<Vec<f64>> = series.iter().map(|s| smooth(s.values)).collect();
    let logs = smoothed
        .iter()
        .flatten()
        .copied()
        .filter(|v| v.is_finite() && *v > 0.0);
    let (lo, hi) = logs.fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), v| {
        (lo.min(v.log10()), hi.max(v.log10()))
    });
    if !lo.is_finite() {
        return img.write_png(path);
    }
    let (lo, hi) = (lo.floor(), hi.ceil().max(lo.floor() + 1.0));
    let steps = series
        .iter()
        .map(|s| s.values.len())
        .max()
        .unwrap_or(1)
        .max(2);
    let to_px = |i: usize, v: f64| -> (f64, f64) {
        let x = MARGIN + (f64::from(WIDTH) - 2.0 * MARGIN) * i as f64 / (steps - 1) as f64;
        let t = (v.log10() - lo) / (hi - lo);
        (
            x,
            f64::from(HEIGHT) - MARGIN - (f64::from(HEIGHT) - 2.0 * MARGIN) * t,
        )
    };
    let mut decade = lo;
    while decade <= hi {
        let (_, y) = to_px(0, 10f64.powf(decade));
        for x in MARGIN as u32..WIDTH - MARGIN as u32 {
            img.put(x, y.round() as u32, [200, 200, 200]);
        }
        decade += 1.0;
    }
    for (s, values) in series.iter().zip(&smoothed) {
        let mut last: Option<(f64, f64)> = None;
        for (i, &v) in values.iter().enumerate() {
            if !(v.is_finite() && v > 0.0) {
                last = None;
                continue;
            }
            let p = to_px(i, v);
            if let Some(q) = last {
                line(&mut img, q, p, s.color);
            }
            last = Some(p);
        }
    }
    img.write_png(path)
}

fn smooth(values: &[f32]) -> Vec<f64> {
    let half = values.len() / 200;
    let prefix: Vec<f64> = std::iter::once(0.0)
        .chain(values.iter().scan(0.0, |acc, &v| {
            *acc += f64::from(v);
            Some(*acc)
        }))
        .collect();
    (0..values.len())
        .map(|i| {
            let (a, b) = (i.saturating_sub(half), (i + half + 1).min(values.len()));
            (prefix[b] - prefix[a]) / (b - a) as f64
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

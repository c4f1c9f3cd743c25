//! Figures as PNG: curves against a step axis with a title, labelled axes with ticks and a
//! legend, drawn by `plotters` with an embedded DejaVu Sans (so a figure looks the same on
//! every machine, with or without system fonts), one PNG per figure.

use std::io::BufWriter;
use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use plotters::coord::Shift;
use plotters::coord::ranged1d::{AsRangedCoord, ValueFormatter};
use plotters::prelude::*;

pub const WIDTH: u32 = 900;
pub const HEIGHT: u32 = 450;

/// The tab10 colours, in the order series are drawn.
const PALETTE: [RGBColor; 6] = [
    RGBColor(31, 119, 180),
    RGBColor(255, 127, 14),
    RGBColor(44, 160, 44),
    RGBColor(214, 39, 40),
    RGBColor(148, 103, 189),
    RGBColor(140, 86, 75),
];

#[derive(Debug, thiserror::Error)]
pub enum PlotError {
    #[error("the embedded font cannot be read")]
    Font,
    #[error("cannot draw {figure}: {message}")]
    Draw { figure: String, message: String },
    #[error("cannot write {path}: {source}")]
    Write {
        path: PathBuf,
        source: std::io::Error,
    },
}

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Axis {
    /// log10 y; values ≤ 0 are gaps.
    Log,
    Linear,
}

/// One curve: y at consecutive steps (the first at `x0`, one x unit apart). Non-finite
/// values are gaps.
pub struct Series<'a> {
    pub name: &'a str,
    pub values: &'a [f32],
}

pub struct Figure<'a> {
    pub title: &'a str,
    pub x_label: &'a str,
    pub y_label: &'a str,
    pub x0: f64,
    pub axis: Axis,
    pub series: Vec<Series<'a>>,
}

impl Figure<'_> {
    /// Draws the figure to `path`. Each series is smoothed with a centred running mean over
    /// 1 % of its length, so the trend shows through noise.
    pub fn write_png(&self, path: &Path) -> Result<(), PlotError> {
        let mut rgb = vec![255u8; (WIDTH * HEIGHT * 3) as usize];
        self.draw(&mut rgb).map_err(|message| PlotError::Draw {
            figure: self.title.to_string(),
            message,
        })?;
        write_rgb(path, WIDTH, HEIGHT, &rgb).map_err(|source| PlotError::Write {
            path: path.to_path_buf(),
            source,
        })
    }

    fn draw(&self, rgb: &mut [u8]) -> Result<(), String> {
        register_font().map_err(|e| e.to_string())?;
        let root = BitMapBackend::with_buffer(rgb, (WIDTH, HEIGHT)).into_drawing_area();
        let shown = |v: f64| v.is_finite() && (self.axis == Axis::Linear || v > 0.0);
        let curves: Vec<Vec<f64>> = self.series.iter().map(|s| smooth(s.values)).collect();
        let (lo, hi) = curves
            .iter()
            .flatten()
            .copied()
            .filter(|&v| shown(v))
            .fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), v| {
                (lo.min(v), hi.max(v))
            });
        let steps = curves.iter().map(Vec::len).max().unwrap_or(0).max(2);
        let x = self.x0..self.x0 + (steps - 1) as f64;
        match (self.axis, lo.is_finite()) {
            (_, false) => self.chart(&root, x, 0.0..1.0, &curves),
            (Axis::Log, true) => {
                let (lo, hi) = (lo * 0.9, if hi > lo { hi * 1.1 } else { lo * 10.0 });
                self.chart(&root, x, (lo..hi).log_scale(), &curves)
            }
            (Axis::Linear, true) => {
                let pad = if hi - lo < 1e-9 {
                    0.5
                } else {
                    0.05 * (hi - lo)
                };
                self.chart(&root, x, lo - pad..hi + pad, &curves)
            }
        }?;
        root.present().map_err(|e| e.to_string())
    }

    fn chart<Y>(
        &self,
        root: &DrawingArea<BitMapBackend<'_>, Shift>,
        x: std::ops::Range<f64>,
        y: Y,
        curves: &[Vec<f64>],
    ) -> Result<(), String>
    where
        Y: AsRangedCoord<Value = f64>,
        Y::CoordDescType: ValueFormatter<f64>,
    {
        let mut chart = ChartBuilder::on(root)
            .caption(self.title, ("sans-serif", 22))
            .margin(12)
            .x_label_area_size(44)
            .y_label_area_size(72)
            .build_cartesian_2d(x, y)
            .map_err(|e| e.to_string())?;
        chart
            .configure_mesh()
            .x_desc(self.x_label)
            .x_label_formatter(&|x| format!("{x:.0}"))
            .y_label_formatter(&|y| tick(*y))
            .y_desc(self.y_label)
            .label_style(("sans-serif", 14))
            .axis_desc_style(("sans-serif", 16))
            .light_line_style(RGBColor(235, 235, 235))
            .draw()
            .map_err(|e| e.to_string())?;
        let log = self.axis == Axis::Log;
        for (i, (series, values)) in self.series.iter().zip(curves).enumerate() {
            let color = PALETTE[i % PALETTE.len()];
            let style = ShapeStyle::from(color).stroke_width(2);
            let mut labelled = false;
            for run in runs(values, |v| v.is_finite() && (!log || v > 0.0)) {
                let points = run.map(|j| (self.x0 + j as f64, values[j]));
                let drawn = chart
                    .draw_series(LineSeries::new(points, style))
                    .map_err(|e| e.to_string())?;
                if !labelled {
                    drawn
                        .label(series.name)
                        .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], style));
                    labelled = true;
                }
            }
        }
        chart
            .configure_series_labels()
            .label_font(("sans-serif", 14))
            .background_style(WHITE.mix(0.85))
            .border_style(BLACK)
            .position(SeriesLabelPosition::UpperRight)
            .draw()
            .map_err(|e| e.to_string())
    }
}

fn register_font() -> Result<(), PlotError> {
    static REGISTERED: OnceLock<bool> = OnceLock::new();
    let ok = *REGISTERED.get_or_init(|| {
        plotters::style::register_font(
            "sans-serif",
            FontStyle::Normal,
            include_bytes!("../assets/DejaVuSans.ttf"),
        )
        .is_ok()
    });
    if ok { Ok(()) } else { Err(PlotError::Font) }
}

/// A y tick's label with three significant digits and no trailing zeros: a log axis's
/// ticks (0.7, 0.3) come from powers of ten and print as 0.7000000000000001 otherwise.
fn tick(v: f64) -> String {
    if v == 0.0 || !v.is_finite() {
        return format!("{v}");
    }
    let decimals = (2 - v.abs().log10().floor() as i32).clamp(0, 12) as usize;
    let s = format!("{v:.decimals$}");
    if s.contains('.') {
        s.trim_end_matches('0').trim_end_matches('.').to_string()
    } else {
        s
    }
}

/// The index ranges of consecutive values that `keep` accepts.
fn runs(values: &[f64], keep: impl Fn(f64) -> bool) -> Vec<std::ops::Range<usize>> {
    let mut out = Vec::new();
    let mut start = None;
    for (i, &v) in values.iter().enumerate() {
        match (keep(v), start) {
            (true, None) => start = Some(i),
            (false, Some(s)) => {
                out.push(s..i);
                start = None;
            }
            _ => {}
        }
    }
    if let Some(s) = start {
        out.push(s..values.len());
    }
    out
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

/// Writes an 8-bit RGB raster (`width × height × 3` bytes, rows top first) as a PNG: the
/// one PNG writer of the project, for figures and the scenes' top-down pictures alike.
pub fn write_rgb(path: &Path, width: u32, height: u32, rgb: &[u8]) -> std::io::Result<()> {
    let file = std::fs::File::create(path)?;
    let mut encoder = png::Encoder::new(BufWriter::new(file), width, height);
    encoder.set_color(png::ColorType::Rgb);
    encoder.set_depth(png::BitDepth::Eight);
    let mut writer = encoder.write_header().map_err(std::io::Error::other)?;
    writer
        .write_image_data(rgb)
        .map_err(std::io::Error::other)?;
    writer.finish().map_err(std::io::Error::other)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ticks_print_three_significant_digits() {
        let got: Vec<String> = [
            0.7000000000000001,
            0.30000000000000004,
            0.0123,
            1500.0,
            2.5,
            0.0,
        ]
        .into_iter()
        .map(tick)
        .collect();
        assert_eq!(got, ["0.7", "0.3", "0.0123", "1500", "2.5", "0"]);
    }

    fn read_png(path: &Path) -> (u32, u32, Vec<u8>) {
        let decoder =
            png::Decoder::new(std::io::BufReader::new(std::fs::File::open(path).unwrap()));
        let mut reader = decoder.read_info().unwrap();
        let mut buf = vec![0; reader.output_buffer_size().unwrap()];
        let info = reader.next_frame(&mut buf).unwrap();
        buf.truncate(info.buffer_size());
        (info.width, info.height, buf)
    }

    fn count(rgb: &[u8], rows: std::ops::Range<u32>, pred: impl Fn(&[u8]) -> bool) -> usize {
        rgb.chunks(3)
            .enumerate()
            .filter(|(i, px)| rows.contains(&(*i as u32 / WIDTH)) && pred(px))
            .count()
    }

    #[test]
    fn a_figure_has_its_curves_in_their_colours_and_text_in_its_title_band() {
        let tmp = tempfile::tempdir().unwrap();
        let path = tmp.path().join("loss.png");
        let falling: Vec<f32> = (0..300).map(|i| 1.0 / (1.0 + i as f32)).collect();
        let gappy: Vec<f32> = (0..300)
            .map(|i| if i % 50 < 10 { f32::NAN } else { 0.5 })
            .collect();
        Figure {
            title: "critic loss",
            x_label: "round",
            y_label: "TD loss",
            x0: 1.0,
            axis: Axis::Log,
            series: vec![
                Series {
                    name: "loss",
                    values: &falling,
                },
                Series {
                    name: "anchor",
                    values: &gappy,
                },
            ],
        }
        .write_png(&path)
        .unwrap();
        let (w, h, rgb) = read_png(&path);
        assert_eq!((w, h), (WIDTH, HEIGHT));
        let is = |c: RGBColor| move |px: &[u8]| px == [c.0, c.1, c.2];
        assert!(
            count(&rgb, 0..HEIGHT, is(PALETTE[0])) > 300,
            "the first curve"
        );
        assert!(
            count(&rgb, 0..HEIGHT, is(PALETTE[1])) > 300,
            "the second curve"
        );
        let dark = |px: &[u8]| px.iter().all(|&c| c < 100);
        assert!(count(&rgb, 0..40, dark) > 50, "the title's glyphs");
        assert!(count(&rgb, HEIGHT - 30..HEIGHT, dark) > 50, "the x label");
    }

    #[test]
    fn a_figure_without_any_finite_value_is_an_empty_frame_and_a_bad_path_names_itself() {
        let tmp = tempfile::tempdir().unwrap();
        let nothing = [f32::NAN, -1.0, 0.0];
        let figure = Figure {
            title: "λ",
            x_label: "round",
            y_label: "λ",
            x0: 0.0,
            axis: Axis::Log,
            series: vec![Series {
                name: "λ",
                values: &nothing,
            }],
        };
        figure.write_png(&tmp.path().join("empty.png")).unwrap();
        let missing = tmp.path().join("no/such/dir/x.png");
        let err = figure.write_png(&missing).unwrap_err();
        assert!(matches!(err, PlotError::Write { ref path, .. } if path == &missing));
    }

    #[test]
    fn runs_split_at_every_rejected_value() {
        let v = [1.0, f64::NAN, 2.0, 3.0, f64::NAN, f64::NAN, 4.0];
        assert_eq!(runs(&v, f64::is_finite), vec![0..1, 2..4, 6..7]);
        assert!(runs(&[], f64::is_finite).is_empty());
    }
}

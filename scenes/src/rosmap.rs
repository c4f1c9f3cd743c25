//! ROS map_server maps (PGM + YAML): export of a robot's raw obstacle grid and import of a
//! map as a scene of extruded walls.

use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use serde::Deserialize;

use crate::SceneError;
use crate::grid::{GridGeometry, OccupancyGrid};
use crate::spec::{
    Floor, Primitive, SCENE_FORMAT_VERSION, SceneKind, SceneSpec, SemanticClass, Shape,
};

/// Height given to walls extruded from an imported map (m).
pub const DEFAULT_WALL_HEIGHT: f64 = 2.5;
/// Largest map accepted, in pixels (4000 x 4000).
const MAX_PIXELS: usize = 16_000_000;
/// map_server's usual thresholds; trinary mode.
const OCCUPIED_THRESH: f64 = 0.65;
const FREE_THRESH: f64 = 0.196;

fn err(msg: impl Into<String>) -> SceneError {
    SceneError::RosMap(msg.into())
}

/// Writes `PREFIX.pgm` (occupied 0, free 254, top row = largest y) and `PREFIX.yaml`.
pub fn export_map(grid: &OccupancyGrid, prefix: &Path) -> Result<(PathBuf, PathBuf), SceneError> {
    let g = grid.geometry;
    let pgm_path = prefix.with_extension("pgm");
    let yaml_path = prefix.with_extension("yaml");
    let mut bytes = format!(
        "P5\n# xnavdp obstacle grid\n{} {}\n255\n",
        g.width, g.height
    )
    .into_bytes();
    for j in (0..g.height).rev() {
        bytes.extend((0..g.width).map(|i| if grid.is_occupied((i, j)) { 0u8 } else { 254 }));
    }
    let image = pgm_path
        .file_name()
        .and_then(|n| n.to_str())
        .ok_or_else(|| err(format!("{} has no usable file name", pgm_path.display())))?;
    let mut yaml = String::new();
    // Writing into a String cannot fail.
    let _ = write!(
        yaml,
        "image: {image}\nmode: trinary\nresolution: {}\norigin: [{}, {}, 0.0]\nnegate: 0\n\
         occupied_thresh: {OCCUPIED_THRESH}\nfree_thresh: {FREE_THRESH}\n",
        g.resolution, g.origin[0], g.origin[1]
    );
    if let Some(dir) = prefix.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).map_err(|source| SceneError::Write {
            path: dir.to_path_buf(),
            source,
        })?;
    }
    for (path, data) in [(&pgm_path, bytes), (&yaml_path, yaml.into_bytes())] {
        std::fs::write(path, data).map_err(|source| SceneError::Write {
            path: path.clone(),
            source,
        })?;
    }
    Ok((pgm_path, yaml_path))
}

/// The fields of a map_server YAML that matter here.
#[derive(Debug, Deserialize)]
struct MapYaml {
    image: String,
    resolution: f64,
    origin: Vec<f64>,
    #[serde(default)]
    negate: i32,
    occupied_thresh: f64,
    #[serde(default = "default_free_thresh")]
    free_thresh: f64,
}

fn default_free_thresh() -> f64 {
    FREE_THRESH
}

/// An 8-bit grey image, top row first.
struct Pgm {
    width: usize,
    height: usize,
    max: u32,
    pixels: Vec<u32>,
}

/// Parses binary (P5) or ASCII (P2) PGM, 8 or 16 bit, checking the data against the header.
fn parse_pgm(data: &[u8]) -> Result<Pgm, SceneError> {
    let mut pos = 0;
    let mut token = |data: &[u8]| -> Result<String, SceneError> {
        loop {
            while pos < data.len() && data[pos].is_ascii_whitespace() {
                pos += 1;
            }
            if pos < data.len() && data[pos] == b'#' {
                while pos < data.len() && data[pos] != b'\n' {
                    pos += 1;
                }
                continue;
            }
            break;
        }
        let start = pos;
        while pos < data.len() && !data[pos].is_ascii_whitespace() {
            pos += 1;
        }
        if start == pos {
            return Err(err("PGM header ends early"));
        }
        Ok(String::from_utf8_lossy(&data[start..pos]).into_owned())
    };
    let magic = token(data)?;
    if magic != "P5" && magic != "P2" {
        return Err(err(format!(
            "not a PGM image (magic `{magic}`, expected P5 or P2)"
        )));
    }
    let mut number = |what: &str| -> Result<usize, SceneError> {
        let t = token(data)?;
        t.parse()
            .map_err(|_| err(format!("PGM header: {what} `{t}` is not a number")))
    };
    let width = number("width")?;
    let height = number("height")?;
    let max = number("maxval")?;
    if width == 0 || height == 0 {
        return Err(err(format!("PGM is {width} x {height} pixels")));
    }
    if !(1..=65535).contains(&max) {
        return Err(err(format!("PGM maxval {max} is outside 1..=65535")));
    }
    let count = width
        .checked_mul(height)
        .filter(|&n| n <= MAX_PIXELS)
        .ok_or_else(|| {
            err(format!(
                "PGM of {width} x {height} pixels is larger than {MAX_PIXELS}"
            ))
        })?;
    let pixels = if magic == "P5" {
        // Exactly one whitespace byte separates the header from the raster.
        let body = data.get(pos + 1..).unwrap_or(&[]);
        let bytes_per = if max < 256 { 1 } else { 2 };
        if body.len() != count * bytes_per {
            return Err(err(format!(
                "PGM header says {width} x {height} pixels ({} bytes) but the file holds {} bytes of pixels",
                count * bytes_per,
                body.len()
            )));
        }
        if bytes_per == 1 {
            body.iter().map(|&b| u32::from(b)).collect()
        } else {
            body.chunks_exact(2)
                .map(|c| u32::from(u16::from_be_bytes([c[0], c[1]])))
                .collect()
        }
    } else {
        let text = String::from_utf8_lossy(&data[pos..]);
        let values: Result<Vec<u32>, _> = text.split_ascii_whitespace().map(str::parse).collect();
        let values = values.map_err(|_| err("PGM (P2) pixel data holds a non-number"))?;
        if values.len() != count {
            return Err(err(format!(
                "PGM header says {width} x {height} = {count} pixels but the file holds {}",
                values.len()
            )));
        }
        values
    };
    if let Some(&v) = pixels.iter().find(|&&v| v > max as u32) {
        return Err(err(format!("PGM pixel value {v} exceeds maxval {max}")));
    }
    Ok(Pgm {
        width,
        height,
        max: max as u32,
        pixels,
    })
}

/// Reads a map_server YAML and its image into an occupancy grid (occupied where the
/// occupancy probability exceeds `occupied_thresh`; unknown counts as free).
pub fn read_map(yaml_path: &Path) -> Result<OccupancyGrid, SceneError> {
    let io = |path: &Path| {
        let path = path.to_path_buf();
        move |source| SceneError::Io { path, source }
    };
    let text = std::fs::read_to_string(yaml_path).map_err(io(yaml_path))?;
    let meta: MapYaml =
        serde_saphyr::from_str(&text).map_err(|e| err(format!("{}: {e}", yaml_path.display())))?;
    if !(meta.resolution.is_finite() && meta.resolution > 0.0) {
        return Err(err(format!(
            "resolution must be positive, got {}",
            meta.resolution
        )));
    }
    if meta.origin.len() != 3 || !meta.origin.iter().all(|v| v.is_finite()) {
        return Err(err(format!(
            "origin must be [x, y, yaw], got {:?}",
            meta.origin
        )));
    }
    if meta.origin[2] != 0.0 {
        return Err(err(format!(
            "origin yaw {} is not supported (only 0)",
            meta.origin[2]
        )));
    }
    for (name, v) in [
        ("occupied_thresh", meta.occupied_thresh),
        ("free_thresh", meta.free_thresh),
    ] {
        if !(0.0..=1.0).contains(&v) {
            return Err(err(format!("{name} must be in [0, 1], got {v}")));
        }
    }
    let image_path = yaml_path
        .parent()
        .map_or_else(|| PathBuf::from(&meta.image), |d| d.join(&meta.image));
    let data = std::fs::read(&image_path).map_err(io(&image_path))?;
    let pgm = parse_pgm(&data).map_err(|e| err(format!("{}: {e}", image_path.display())))?;
    let geometry = GridGeometry {
        origin: [meta.origin[0], meta.origin[1]],
        resolution: meta.resolution,
        width: pgm.width,
        height: pgm.height,
    };
    let mut occupied = vec![false; geometry.len()];
    for (row, chunk) in pgm.pixels.chunks_exact(pgm.width).enumerate() {
        let j = pgm.height - 1 - row;
        for (i, &v) in chunk.iter().enumerate() {
            let shade = f64::from(v) / f64::from(pgm.max);
            let p = if meta.negate == 0 { 1.0 - shade } else { shade };
            occupied[geometry.index((i, j))] = p > meta.occupied_thresh;
        }
    }
    Ok(OccupancyGrid { geometry, occupied })
}

/// Turns a ROS map into a scene: occupied cells become full-height wall boxes, merged into
/// maximal vertical stacks of identical row runs so a map gives few primitives.
pub fn import_map(yaml_path: &Path, wall_height: f64) -> Result<SceneSpec, SceneError> {
    if !(wall_height.is_finite() && wall_height > 0.0) {
        return Err(err(format!(
            "wall height must be positive, got {wall_height}"
        )));
    }
    let grid = read_map(yaml_path)?;
    let g = grid.geometry;
    let mut open: Vec<(usize, usize, usize)> = Vec::new(); // (i0, i1, j0) of growing boxes
    let mut boxes: Vec<(usize, usize, usize, usize)> = Vec::new();
    for j in 0..=g.height {
        let runs = if j < g.height {
            row_runs(&grid, j)
        } else {
            Vec::new()
        };
        let mut still_open = Vec::with_capacity(runs.len());
        for &(i0, i1, j0) in &open {
            if runs.contains(&(i0, i1)) {
                still_open.push((i0, i1, j0));
            } else {
                boxes.push((i0, i1, j0, j));
            }
        }
        for (i0, i1) in runs {
            if !still_open.iter().any(|&(a, b, _)| (a, b) == (i0, i1)) {
                still_open.push((i0, i1, j));
            }
        }
        open = still_open;
    }
    let at = |i: usize, o: f64| o + i as f64 * g.resolution;
    let primitives = boxes
        .into_iter()
        .map(|(i0, i1, j0, j1)| {
            Primitive::new(
                SemanticClass::Wall,
                Shape::aabb(
                    [at(i0, g.origin[0]), at(j0, g.origin[1]), 0.0],
                    [at(i1, g.origin[0]), at(j1, g.origin[1]), wall_height],
                ),
            )
        })
        .collect();
    let id = yaml_path.file_stem().map_or_else(
        || "imported".to_string(),
        |s| s.to_string_lossy().into_owned(),
    );
    let spec = SceneSpec {
        format_version: SCENE_FORMAT_VERSION,
        id,
        kind: SceneKind::Imported,
        seed: 0,
        floor: Floor {
            min: g.origin,
            max: [at(g.width, g.origin[0]), at(g.height, g.origin[1])],
        },
        primitives,
    };
    spec.validate()?;
    Ok(spec)
}

/// Maximal runs `[i0, i1)` of occupied cells in row `j`.
fn row_runs(grid: &OccupancyGrid, j: usize) -> Vec<(usize, usize)> {
    let w = grid.geometry.width;
    let mut runs = Vec::new();
    let mut i = 0;
    while i < w {
        if grid.is_occupied((i, j)) {
            let start = i;
            while i < w && grid.is_occupied((i, j)) {
                i += 1;
            }
            runs.push((start, i));
        } else {
            i += 1;
        }
    }
    runs
}

//! Top-down pictures of a scene: obstacles by class, a robot's free space, an A* path.

use std::path::Path;

use crate::SceneError;
use crate::grid::RobotMap;
use crate::spec::{SceneSpec, Shape};

/// What to draw over the scene.
#[derive(Clone, Copy, Default)]
pub struct Overlay<'a> {
    /// Tints cells free for this robot green and cells it cannot use red.
    pub map: Option<&'a RobotMap>,
    /// A polyline in world metres, drawn in blue with the start green and the end red.
    pub path: Option<&'a [[f64; 2]]>,
    /// Thin orange polylines in world metres under the path: an episode's committed chunks.
    pub chunks: &'a [Vec<[f64; 2]>],
    /// Black dots (world metres): where the robot collided.
    pub marks: &'a [[f64; 2]],
    /// A goal, drawn as a red ring.
    pub goal: Option<[f64; 2]>,
}

/// An RGB raster with the floor's `min` corner at the bottom left.
pub struct TopDownImage {
    pub width: u32,
    pub height: u32,
    pub rgb: Vec<u8>,
}

/// Renders at `px_per_m` pixels per metre.
pub fn render(spec: &SceneSpec, overlay: Overlay<'_>, px_per_m: f64) -> TopDownImage {
    let size = spec.floor.size();
    let width = ((size[0] * px_per_m).ceil() as u32).max(1);
    let height = ((size[1] * px_per_m).ceil() as u32).max(1);
    let mut img = TopDownImage {
        width,
        height,
        rgb: vec![245; (width * height * 3) as usize],
    };
    let to_world = |px: u32, py: u32| {
        [
            spec.floor.min[0] + (px as f64 + 0.5) / px_per_m,
            spec.floor.min[1] + (height - 1 - py) as f64 / px_per_m + 0.5 / px_per_m,
        ]
    };
    if let Some(map) = overlay.map {
        let g = map.geometry();
        for py in 0..height {
            for px in 0..width {
                if let Some(cell) = g.cell_at(to_world(px, py)) {
                    let color = if map.is_free(cell) {
                        [222, 242, 222]
                    } else {
                        [245, 200, 190]
                    };
                    img.put(px, py, color);
                }
            }
        }
    }
    // Lower primitives first, so a table top covers its legs and the floor shows the tallest.
    let mut order: Vec<_> = spec.primitives.iter().collect();
    order.sort_by(|a, b| a.shape.z_range()[1].total_cmp(&b.shape.z_range()[1]));
    for p in order {
        let [x0, y0, x1, y1] = p.shape.planar_bounds();
        let px0 = ((x0 - spec.floor.min[0]) * px_per_m).floor().max(0.0) as u32;
        let px1 = (((x1 - spec.floor.min[0]) * px_per_m).ceil().max(0.0) as u32).min(width);
        let row = |y: f64| height as f64 - (y - spec.floor.min[1]) * px_per_m;
        let py0 = row(y1).floor().max(0.0) as u32;
        let py1 = (row(y0).ceil().max(0.0) as u32).min(height);
        for py in py0..py1 {
            for px in px0..px1 {
                if contains(&p.shape, to_world(px, py)) {
                    img.put(px, py, p.color);
                }
            }
        }
    }
    let to_px = |q: [f64; 2]| {
        (
            (q[0] - spec.floor.min[0]) * px_per_m,
            height as f64 - (q[1] - spec.floor.min[1]) * px_per_m,
        )
    };
    for chunk in overlay.chunks {
        img.polyline(chunk.iter().map(|&q| to_px(q)), 0.8, [240, 140, 20]);
    }
    if let Some(goal) = overlay.goal {
        let (g, r) = (to_px(goal), (0.25 * px_per_m).max(4.0));
        img.dot(g.0, g.1, r, [220, 30, 30]);
        img.dot(g.0, g.1, r * 0.6, [245, 245, 245]);
    }
    if let Some(path) = overlay.path {
        img.polyline(path.iter().map(|&q| to_px(q)), 1.5, [30, 80, 220]);
        let r = (0.15 * px_per_m).max(3.0);
        if let (Some(&first), Some(&last)) = (path.first(), path.last()) {
            let (s, e) = (to_px(first), to_px(last));
            img.dot(s.0, s.1, r, [20, 170, 40]);
            img.dot(e.0, e.1, r, [220, 30, 30]);
        }
    }
    for &m in overlay.marks {
        let c = to_px(m);
        img.dot(c.0, c.1, (0.06 * px_per_m).max(2.0), [20, 20, 20]);
    }
    img
}

fn contains(shape: &Shape, p: [f64; 2]) -> bool {
    match *shape {
        Shape::Cuboid {
            center,
            half_extents,
            yaw,
        } => {
            let (s, c) = yaw.sin_cos();
            let (dx, dy) = (p[0] - center[0], p[1] - center[1]);
            (c * dx + s * dy).abs() <= half_extents[0]
                && (-s * dx + c * dy).abs() <= half_extents[1]
        }
        Shape::Cylinder { center, radius, .. } => {
            let (dx, dy) = (p[0] - center[0], p[1] - center[1]);
            dx * dx + dy * dy <= radius * radius
        }
    }
}

impl TopDownImage {
    /// Sets one pixel; outside the image it does nothing.
    pub fn put(&mut self, px: u32, py: u32, color: [u8; 3]) {
        if px < self.width && py < self.height {
            let i = ((py * self.width + px) * 3) as usize;
            self.rgb[i..i + 3].copy_from_slice(&color);
        }
    }

    /// Dots of radius `r` along the segments between pixel points.
    fn polyline(&mut self, points: impl Iterator<Item = (f64, f64)>, r: f64, color: [u8; 3]) {
        let points: Vec<(f64, f64)> = points.collect();
        for seg in points.windows(2) {
            let (a, b) = (seg[0], seg[1]);
            let steps = ((b.0 - a.0).abs().max((b.1 - a.1).abs()).ceil() as usize).max(1);
            for s in 0..=steps {
                let t = s as f64 / steps as f64;
                self.dot(a.0 + (b.0 - a.0) * t, a.1 + (b.1 - a.1) * t, r, color);
            }
        }
    }

    fn dot(&mut self, cx: f64, cy: f64, r: f64, color: [u8; 3]) {
        let (x0, x1) = ((cx - r).floor() as i64, (cx + r).ceil() as i64);
        let (y0, y1) = ((cy - r).floor() as i64, (cy + r).ceil() as i64);
        for y in y0.max(0)..y1 {
            for x in x0.max(0)..x1 {
                let (dx, dy) = (x as f64 + 0.5 - cx, y as f64 + 0.5 - cy);
                if dx * dx + dy * dy <= r * r {
                    self.put(x as u32, y as u32, color);
                }
            }
        }
    }

    pub fn write_png(&self, path: &Path) -> Result<(), SceneError> {
        xnavdp_plots::write_rgb(path, self.width, self.height, &self.rgb).map_err(|source| {
            SceneError::Write {
                path: path.to_path_buf(),
                source,
            }
        })
    }
}

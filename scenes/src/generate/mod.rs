//! Procedural scene generators, deterministic from `(kind, seed)`.
//!
//! Same bytes on every machine: the generators use only IEEE-exact arithmetic (+, −, ×, ÷,
//! sqrt) and a portable ChaCha RNG; coordinates are snapped to 5 cm so the JSON stays short.
//! Orientations are multiples of 90° expressed by swapping extents, so no trigonometry runs
//! while a scene is built.

mod commercial;
mod home;

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::spec::{
    Floor, Primitive, SCENE_FORMAT_VERSION, SceneKind, SceneSpec, SemanticClass, Shape,
};

/// Generates the scene of a procedural family from its seed.
///
/// Panics only for [`SceneKind::Imported`], which has no generator; use
/// [`generate_checked`] where the kind comes from outside.
pub fn generate(kind: SceneKind, seed: u64, id: &str) -> SceneSpec {
    generate_checked(kind, seed, id).expect("home and commercial scenes have generators")
}

/// Like [`generate`], `None` for a kind without a generator.
pub fn generate_checked(kind: SceneKind, seed: u64, id: &str) -> Option<SceneSpec> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let (floor, primitives) = match kind {
        SceneKind::Home => {
            rng.set_stream(1);
            home::generate(&mut Builder::new(rng))
        }
        SceneKind::Commercial => {
            rng.set_stream(2);
            commercial::generate(&mut Builder::new(rng))
        }
        SceneKind::Imported => return None,
    };
    Some(SceneSpec {
        format_version: SCENE_FORMAT_VERSION,
        id: id.to_string(),
        kind,
        seed,
        floor,
        primitives,
    })
}

/// Snaps a length to the 5 cm lattice; division by 20 gives the shortest decimal in JSON.
pub(crate) fn snap(v: f64) -> f64 {
    (v * 20.0).round() / 20.0
}

/// Rounds to the micrometre: strips float noise, changes no geometry.
fn micro(v: f64) -> f64 {
    (v * 1e6).round() / 1e6
}

/// A planar axis-aligned rectangle `[x0, y0, x1, y1]` used for placement bookkeeping.
#[derive(Clone, Copy, Debug, PartialEq)]
pub(crate) struct Rect {
    pub x0: f64,
    pub y0: f64,
    pub x1: f64,
    pub y1: f64,
}

impl Rect {
    pub fn new(x0: f64, y0: f64, x1: f64, y1: f64) -> Rect {
        Rect { x0, y0, x1, y1 }
    }

    pub fn w(&self) -> f64 {
        self.x1 - self.x0
    }

    pub fn h(&self) -> f64 {
        self.y1 - self.y0
    }

    pub fn grown(&self, m: f64) -> Rect {
        Rect::new(self.x0 - m, self.y0 - m, self.x1 + m, self.y1 + m)
    }

    pub fn overlaps(&self, o: &Rect) -> bool {
        self.x0 < o.x1 && o.x0 < self.x1 && self.y0 < o.y1 && o.y0 < self.y1
    }

    pub fn contains_rect(&self, o: &Rect) -> bool {
        o.x0 >= self.x0 && o.x1 <= self.x1 && o.y0 >= self.y0 && o.y1 <= self.y1
    }
}

/// Accumulates primitives and the planar rectangles already taken.
pub(crate) struct Builder {
    pub rng: ChaCha8Rng,
    pub primitives: Vec<Primitive>,
    /// Footprints of placed furniture and structures, to keep passages between them.
    pub taken: Vec<Rect>,
}

impl Builder {
    fn new(rng: ChaCha8Rng) -> Builder {
        Builder {
            rng,
            primitives: Vec::new(),
            taken: Vec::new(),
        }
    }

    /// A uniform length in `[lo, hi]`, snapped to 5 cm (`lo` when the range is empty).
    pub fn len(&mut self, lo: f64, hi: f64) -> f64 {
        if hi <= lo {
            return snap(lo);
        }
        snap(self.rng.random_range(lo..=hi))
    }

    pub fn chance(&mut self, p: f64) -> bool {
        self.rng.random_bool(p)
    }

    pub fn pick<T: Copy>(&mut self, items: &[T]) -> T {
        items[self.rng.random_range(0..items.len())]
    }

    /// A solid box from `z0` to `z1` over `r`, rounded with [`micro`].
    pub fn block(&mut self, class: SemanticClass, r: Rect, z0: f64, z1: f64) {
        let q = micro;
        self.primitives.push(Primitive::new(
            class,
            Shape::Cuboid {
                center: [
                    q((r.x0 + r.x1) / 2.0),
                    q((r.y0 + r.y1) / 2.0),
                    q((z0 + z1) / 2.0),
                ],
                half_extents: [q(r.w() / 2.0), q(r.h() / 2.0), q((z1 - z0) / 2.0)],
                yaw: 0.0,
            },
        ));
    }

    pub fn pillar(&mut self, x: f64, y: f64, radius: f64, height: f64) {
        self.primitives.push(Primitive::new(
            SemanticClass::Pillar,
            Shape::Cylinder {
                center: [micro(x), micro(y), micro(height / 2.0)],
                radius: micro(radius),
                half_height: micro(height / 2.0),
            },
        ));
    }

    /// A table: a top slab at `top` metres on four legs, free space below the slab.
    pub fn table(&mut self, r: Rect, top: f64) {
        let slab = 0.04;
        let leg = 0.05;
        self.block(SemanticClass::Table, r, top - slab, top);
        for (x, y) in [
            (r.x0, r.y0),
            (r.x1 - leg, r.y0),
            (r.x0, r.y1 - leg),
            (r.x1 - leg, r.y1 - leg),
        ] {
            self.block(
                SemanticClass::Table,
                Rect::new(x, y, x + leg, y + leg),
                0.0,
                top - slab,
            );
        }
    }

    /// Whether `r` (grown by `gap`) is clear of everything taken.
    pub fn is_clear(&self, r: &Rect, gap: f64) -> bool {
        let g = r.grown(gap);
        self.taken.iter().all(|t| !t.overlaps(&g))
    }

    fn finish(&mut self) -> Vec<Primitive> {
        std::mem::take(&mut self.primitives)
    }
}

/// An axis-aligned wall along x (`horizontal`) or y from `a` to `b` at coordinate `c`, with
/// door gaps `(start, end)` cut out; each gap gets a lintel (door frame) above robot height.
pub(crate) fn wall_with_gaps(
    b: &mut Builder,
    horizontal: bool,
    c: f64,
    span: (f64, f64),
    gaps: &[(f64, f64)],
    thickness: f64,
    height: f64,
) {
    let half = thickness / 2.0;
    let rect = |s: f64, e: f64| {
        if horizontal {
            Rect::new(s, c - half, e, c + half)
        } else {
            Rect::new(c - half, s, c + half, e)
        }
    };
    let mut start = span.0;
    let mut sorted = gaps.to_vec();
    sorted.sort_by(|x, y| x.0.total_cmp(&y.0));
    for &(g0, g1) in &sorted {
        if g0 > start {
            b.block(SemanticClass::Wall, rect(start, g0), 0.0, height);
        }
        b.block(SemanticClass::DoorFrame, rect(g0, g1), DOOR_HEIGHT, height);
        start = g1;
    }
    if span.1 > start {
        b.block(SemanticClass::Wall, rect(start, span.1), 0.0, height);
    }
}

/// Clear height of a door opening; the lintel spans from here to the ceiling.
pub(crate) const DOOR_HEIGHT: f64 = 2.05;

pub(crate) fn finish(b: &mut Builder, floor: Rect) -> (Floor, Vec<Primitive>) {
    (
        Floor {
            min: [floor.x0, floor.y0],
            max: [floor.x1, floor.y1],
        },
        b.finish(),
    )
}

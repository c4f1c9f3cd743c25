//! `commercial`: halls 15–40 m across with long shelf aisles, a pillar grid, checkout
//! counters, café tables, and long interior walls that force detours.

use rand::Rng;

use super::{Builder, Rect, finish};
use crate::spec::{Floor, Primitive, SemanticClass};

const WALL_HEIGHT: f64 = 4.0;
const EXTERIOR: f64 = 0.3;

pub(super) fn generate(b: &mut Builder) -> (Floor, Vec<Primitive>) {
    let w = b.len(15.0, 40.0);
    let h = b.len(15.0, 40.0);
    let outer = Rect::new(0.0, 0.0, w, h);
    let inner = Rect::new(EXTERIOR, EXTERIOR, w - EXTERIOR, h - EXTERIOR);
    for r in [
        Rect::new(0.0, 0.0, w, EXTERIOR),
        Rect::new(0.0, h - EXTERIOR, w, h),
        Rect::new(0.0, EXTERIOR, EXTERIOR, h - EXTERIOR),
        Rect::new(w - EXTERIOR, EXTERIOR, w, h - EXTERIOR),
    ] {
        b.block(SemanticClass::Wall, r, 0.0, WALL_HEIGHT);
    }

    let blocks = if w * h >= 500.0 { 2 } else { 1 };
    for _ in 0..blocks {
        shelf_block(b, &inner);
    }
    let long_walls = if w.max(h) >= 25.0 { 2 } else { 1 };
    let mut walls = Vec::new();
    for _ in 0..long_walls {
        long_wall(b, &inner, &mut walls);
    }
    counters(b, &inner);
    pillars(b, &inner);
    cafe(b, &inner);
    finish(b, outer)
}

/// A wall from one exterior wall across 45–75 % of the hall, leaving a passage of at least
/// 3 m at its free end: the way around it is a long U-turn. Long walls keep 4 m between
/// each other and 2 m to everything else.
fn long_wall(b: &mut Builder, inner: &Rect, walls: &mut Vec<Rect>) {
    for _ in 0..20 {
        let horizontal = b.chance(0.5);
        let (along, across) = if horizontal {
            ((inner.x0, inner.x1), (inner.y0, inner.y1))
        } else {
            ((inner.y0, inner.y1), (inner.x0, inner.x1))
        };
        let span = along.1 - along.0;
        let length = b.len(span * 0.45, (span * 0.75).min(span - 3.0));
        let c = b.len(across.0 + 4.0, across.1 - 4.0);
        let from_low = b.chance(0.5);
        let (s0, s1) = if from_low {
            (along.0, along.0 + length)
        } else {
            (along.1 - length, along.1)
        };
        let r = if horizontal {
            Rect::new(s0, c - 0.1, s1, c + 0.1)
        } else {
            Rect::new(c - 0.1, s0, c + 0.1, s1)
        };
        let apart = walls.iter().all(|w| !w.overlaps(&r.grown(4.0)));
        if apart && b.is_clear(&r, 2.0) {
            b.block(SemanticClass::Wall, r, 0.0, 3.0);
            b.taken.push(r);
            walls.push(r);
            return;
        }
    }
}

/// One to three checkout counters in a row, 1.5 m from a wall.
fn counters(b: &mut Builder, inner: &Rect) {
    let count = b.rng.random_range(1..=3usize);
    let side = b.pick(&[0u8, 1, 2, 3]);
    let horizontal = side < 2;
    let span = if horizontal { inner.w() } else { inner.h() };
    let mut at = b.len(2.0, span / 2.0);
    for _ in 0..count {
        let length = b.len(1.5, 3.0);
        let depth = b.len(0.6, 0.8);
        if at + length > span - 2.0 {
            return;
        }
        let off = 1.5;
        let r = match side {
            0 => Rect::new(
                inner.x0 + at,
                inner.y0 + off,
                inner.x0 + at + length,
                inner.y0 + off + depth,
            ),
            1 => Rect::new(
                inner.x0 + at,
                inner.y1 - off - depth,
                inner.x0 + at + length,
                inner.y1 - off,
            ),
            2 => Rect::new(
                inner.x0 + off,
                inner.y0 + at,
                inner.x0 + off + depth,
                inner.y0 + at + length,
            ),
            _ => Rect::new(
                inner.x1 - off - depth,
                inner.y0 + at,
                inner.x1 - off,
                inner.y0 + at + length,
            ),
        };
        if b.is_clear(&r, 1.2) {
            b.block(SemanticClass::Counter, r, 0.0, 1.0);
            b.taken.push(r);
        }
        at += length + b.len(1.5, 2.5);
    }
}

/// Rows of double-sided shelves along the longer side of a block, 1.2–2.0 m aisles between
/// them and cross aisles every 5–9 m. Blocks keep 2 m from each other.
fn shelf_block(b: &mut Builder, inner: &Rect) {
    let margin = 1.5;
    let Some(block) = (0..30).find_map(|_| {
        let bw = b.len(inner.w() * 0.3, inner.w() * 0.6);
        let bh = b.len(inner.h() * 0.3, inner.h() * 0.6);
        let x0 = b.len(inner.x0 + margin, inner.x1 - margin - bw);
        let y0 = b.len(inner.y0 + margin, inner.y1 - margin - bh);
        let r = Rect::new(x0, y0, x0 + bw, y0 + bh);
        b.is_clear(&r, 2.0).then_some(r)
    }) else {
        return;
    };
    let (bw, bh) = (block.w(), block.h());
    let rows_along_x = bw >= bh;
    let depth = b.len(0.5, 1.0);
    let aisle = b.len(1.2, 2.0);
    let segment = b.len(5.0, 9.0);
    let cross = b.len(1.6, 2.0);
    let top = b.len(1.8, 2.4);
    let (long, short) = if rows_along_x { (bw, bh) } else { (bh, bw) };
    let rows = ((short + aisle) / (depth + aisle)).floor() as usize;
    for row in 0..rows {
        let a0 = row as f64 * (depth + aisle);
        let mut s = 0.0;
        while s < long - 1.0 {
            let e = (s + segment).min(long);
            let r = if rows_along_x {
                Rect::new(
                    block.x0 + s,
                    block.y0 + a0,
                    block.x0 + e,
                    block.y0 + a0 + depth,
                )
            } else {
                Rect::new(
                    block.x0 + a0,
                    block.y0 + s,
                    block.x0 + a0 + depth,
                    block.y0 + e,
                )
            };
            if b.is_clear(&r, 1.0) && inner.grown(-margin).contains_rect(&r) {
                b.block(SemanticClass::Shelf, r, 0.0, top);
                b.taken.push(r);
            }
            s = e + cross;
        }
    }
}

/// A grid of floor-to-ceiling pillars wherever they leave at least 0.9 m to everything.
fn pillars(b: &mut Builder, inner: &Rect) {
    let spacing = b.len(5.0, 8.0);
    let radius = b.pick(&[0.2, 0.25, 0.3, 0.35]);
    let mut y = inner.y0 + b.len(2.0, spacing);
    while y < inner.y1 - 1.5 {
        let mut x = inner.x0 + b.len(2.0, spacing);
        while x < inner.x1 - 1.5 {
            let r = Rect::new(x - radius, y - radius, x + radius, y + radius);
            if b.is_clear(&r, 0.9) {
                b.pillar(x, y, radius, WALL_HEIGHT);
                b.taken.push(r);
            }
            x += spacing;
        }
        y += spacing;
    }
}

/// A few café tables: a quadruped passes under them, a humanoid does not.
fn cafe(b: &mut Builder, inner: &Rect) {
    let count = b.rng.random_range(2..=6usize);
    for _ in 0..count {
        for _ in 0..15 {
            let (tw, th) = if b.chance(0.5) {
                (1.2, 0.8)
            } else {
                (0.8, 1.2)
            };
            let x = b.len(inner.x0 + 1.0, inner.x1 - 1.0 - tw);
            let y = b.len(inner.y0 + 1.0, inner.y1 - 1.0 - th);
            let r = Rect::new(x, y, x + tw, y + th);
            if b.is_clear(&r, 1.0) {
                b.table(r, 0.74);
                b.taken.push(r);
                break;
            }
        }
    }
}

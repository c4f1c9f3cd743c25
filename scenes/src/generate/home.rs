//! `home`: apartments of 3–7 rooms split by interior walls with 0.8–1.0 m doors, furniture
//! with real heights, a dead-end corridor in about half of them and a U-shaped alcove trap.

use rand::Rng;

use super::{Builder, Rect, finish, wall_with_gaps};
use crate::spec::{Floor, Primitive, SemanticClass};

const WALL_HEIGHT: f64 = 2.6;
const EXTERIOR: f64 = 0.2;
const INTERIOR: f64 = 0.1;
const MIN_ROOM: f64 = 2.4;
/// Free margin kept between furniture and other taken rectangles, so a 0.6 m wide robot
/// still passes between them.
const FURNITURE_GAP: f64 = 0.8;

/// A room under construction; corridors are never split and stay unfurnished.
struct Room {
    rect: Rect,
    corridor: bool,
}

/// A door opening in a straight wall at coordinate `c` (y for horizontal walls, else x).
struct Door {
    horizontal: bool,
    c: f64,
    gap: (f64, f64),
}

pub(super) fn generate(b: &mut Builder) -> (Floor, Vec<Primitive>) {
    let w = b.len(8.0, 16.0);
    let h = b.len(6.0, 12.0);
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

    let max_rooms = ((inner.w() * inner.h()) / 9.0).floor().clamp(3.0, 7.0) as usize;
    let target = b.rng.random_range(3..=max_rooms);
    let mut rooms = vec![Room {
        rect: inner,
        corridor: false,
    }];
    let mut doors: Vec<Door> = Vec::new();
    let mut want_corridor = b.chance(0.5);
    let mut unsplittable = 0;
    while rooms.len() < target && unsplittable < rooms.len() {
        // Split the largest room that can still be split.
        let mut order: Vec<usize> = (0..rooms.len()).filter(|&i| !rooms[i].corridor).collect();
        order.sort_by(|&a, &c| area(&rooms[c].rect).total_cmp(&area(&rooms[a].rect)));
        let Some(&pick) = order.get(unsplittable) else {
            break;
        };
        match split_room(b, &rooms[pick].rect, &doors, want_corridor) {
            Some((a, c, door, corridor_side)) => {
                doors.push(door);
                rooms[pick] = Room {
                    rect: a,
                    corridor: corridor_side == Some(0),
                };
                rooms.push(Room {
                    rect: c,
                    corridor: corridor_side == Some(1),
                });
                want_corridor &= corridor_side.is_none();
                unsplittable = 0;
            }
            None => unsplittable += 1,
        }
    }

    // Keep the space in front of every door free of furniture on both sides.
    for d in &doors {
        let zone = if d.horizontal {
            Rect::new(d.gap.0 - 0.2, d.c - 1.1, d.gap.1 + 0.2, d.c + 1.1)
        } else {
            Rect::new(d.c - 1.1, d.gap.0 - 0.2, d.c + 1.1, d.gap.1 + 0.2)
        };
        b.taken.push(zone);
    }

    let mut rooms_by_area: Vec<&Room> = rooms.iter().filter(|r| !r.corridor).collect();
    rooms_by_area.sort_by(|a, c| area(&c.rect).total_cmp(&area(&a.rect)));
    // The U trap goes in the largest room that has space for it (rooms of 4 m and more).
    for room in &rooms_by_area {
        if u_trap(b, &room.rect) {
            break;
        }
    }
    for room in &rooms {
        if !room.corridor {
            furnish(b, &room.rect);
        }
    }
    finish(b, outer)
}

fn area(r: &Rect) -> f64 {
    r.w() * r.h()
}

/// Splits `r` by a wall with one door. Normally the wall runs across the longer side; a
/// corridor split instead runs along it, leaving a 1.2–1.5 m strip whose door sits at one
/// end, which makes a dead-end corridor. Returns the two halves, the door and which half
/// (0 or 1) is the corridor.
fn split_room(
    b: &mut Builder,
    r: &Rect,
    doors: &[Door],
    corridor: bool,
) -> Option<(Rect, Rect, Door, Option<usize>)> {
    let long_x = r.w() >= r.h();
    for _ in 0..20 {
        let (horizontal, c, corridor_side) = if corridor {
            let width = b.len(1.2, 1.5);
            let low = b.chance(0.5);
            // A wall along the long side: horizontal when the room is wider than tall.
            let horizontal = long_x;
            let (lo, hi) = if horizontal {
                (r.y0, r.y1)
            } else {
                (r.x0, r.x1)
            };
            if hi - lo < width + MIN_ROOM + INTERIOR {
                return None;
            }
            let c = if low {
                lo + width + INTERIOR / 2.0
            } else {
                hi - width - INTERIOR / 2.0
            };
            (horizontal, c, Some(if low { 0 } else { 1 }))
        } else {
            // A wall across the long side: vertical (constant x) when the room is wide.
            let horizontal = !long_x;
            let (lo, hi) = if horizontal {
                (r.y0, r.y1)
            } else {
                (r.x0, r.x1)
            };
            let c = b.len(lo + (hi - lo) * 0.35, lo + (hi - lo) * 0.65);
            if c - lo < MIN_ROOM || hi - c < MIN_ROOM {
                return None;
            }
            (horizontal, c, None)
        };
        let (s0, s1) = if horizontal {
            (r.x0, r.x1)
        } else {
            (r.y0, r.y1)
        };
        // A new wall must not end in an existing door of the walls it meets.
        let blocks_door = doors.iter().any(|d| {
            d.horizontal != horizontal
                && (d.c - s0).abs().min((d.c - s1).abs()) < 0.2
                && c > d.gap.0 - 0.6
                && c < d.gap.1 + 0.6
        });
        if blocks_door {
            continue;
        }
        let width = b.pick(&[0.8, 0.9, 1.0]);
        let gap_start = if corridor_side.is_some() {
            // At one end of the corridor, so its other end is a dead end.
            if b.chance(0.5) {
                s0 + 0.2
            } else {
                s1 - 0.2 - width
            }
        } else {
            b.len(s0 + 0.3, s1 - 0.3 - width)
        };
        let gap = (gap_start, gap_start + width);
        wall_with_gaps(b, horizontal, c, (s0, s1), &[gap], INTERIOR, WALL_HEIGHT);
        let half = INTERIOR / 2.0;
        let (a, d) = if horizontal {
            (
                Rect::new(r.x0, r.y0, r.x1, c - half),
                Rect::new(r.x0, c + half, r.x1, r.y1),
            )
        } else {
            (
                Rect::new(r.x0, r.y0, c - half, r.y1),
                Rect::new(c + half, r.y0, r.x1, r.y1),
            )
        };
        return Some((a, d, Door { horizontal, c, gap }, corridor_side));
    }
    None
}

/// A three-sided alcove of full-height walls, 1.2–1.8 m wide and 1.2–2.0 m deep, open to one
/// side: a robot that heads straight for a goal behind it drives in and must back out.
fn u_trap(b: &mut Builder, room: &Rect) -> bool {
    let inner_w = b.len(1.2, 1.8);
    let depth = b.len(1.2, 2.0);
    let t = INTERIOR;
    let open = b.pick(&[0u8, 1, 2, 3]);
    // Outer size: across the opening and along the depth.
    let (ow, oh) = if open < 2 {
        (inner_w + 2.0 * t, depth + t)
    } else {
        (depth + t, inner_w + 2.0 * t)
    };
    let margin = 0.9;
    if room.w() < ow + 2.0 * margin || room.h() < oh + 2.0 * margin {
        return false;
    }
    for _ in 0..20 {
        let x0 = b.len(room.x0 + margin, room.x1 - margin - ow);
        let y0 = b.len(room.y0 + margin, room.y1 - margin - oh);
        let outer = Rect::new(x0, y0, x0 + ow, y0 + oh);
        if !room.grown(-margin).contains_rect(&outer) || !b.is_clear(&outer, margin) {
            continue;
        }
        let (x1, y1) = (outer.x1, outer.y1);
        let walls = match open {
            // Open towards −y: back wall at the top.
            0 => [
                Rect::new(x0, y1 - t, x1, y1),
                Rect::new(x0, y0, x0 + t, y1 - t),
                Rect::new(x1 - t, y0, x1, y1 - t),
            ],
            // Open towards +y.
            1 => [
                Rect::new(x0, y0, x1, y0 + t),
                Rect::new(x0, y0 + t, x0 + t, y1),
                Rect::new(x1 - t, y0 + t, x1, y1),
            ],
            // Open towards −x.
            2 => [
                Rect::new(x1 - t, y0, x1, y1),
                Rect::new(x0, y0, x1 - t, y0 + t),
                Rect::new(x0, y1 - t, x1 - t, y1),
            ],
            _ => [
                Rect::new(x0, y0, x0 + t, y1),
                Rect::new(x0 + t, y0, x1, y0 + t),
                Rect::new(x0 + t, y1 - t, x1, y1),
            ],
        };
        for w in walls {
            b.block(SemanticClass::Wall, w, 0.0, WALL_HEIGHT);
        }
        b.taken.push(outer);
        return true;
    }
    false
}

/// What a piece of furniture is and how it sits.
#[derive(Clone, Copy)]
enum Item {
    DiningTable,
    CoffeeTable,
    Sofa,
    Bed,
    Shelf,
    Cabinet,
    Counter,
    Chair,
}

impl Item {
    /// Size along the wall (or x for free-standing items), depth, and whether it stands
    /// against a wall.
    fn size(self, b: &mut Builder) -> (f64, f64, bool) {
        match self {
            Item::DiningTable => (b.len(1.0, 1.6), b.len(0.7, 0.9), false),
            Item::CoffeeTable => (b.len(0.8, 1.2), b.len(0.5, 0.6), false),
            Item::Sofa => (b.len(1.6, 2.2), b.len(0.8, 0.95), true),
            Item::Bed => (b.len(0.9, 1.6), b.len(1.95, 2.1), true),
            Item::Shelf => (b.len(0.8, 1.8), b.len(0.35, 0.45), true),
            Item::Cabinet => (b.len(0.6, 1.2), b.len(0.5, 0.6), true),
            Item::Counter => (b.len(1.8, 3.0), 0.6, true),
            Item::Chair => (0.45, 0.45, false),
        }
    }

    fn build(self, b: &mut Builder, r: Rect) {
        match self {
            Item::DiningTable => b.table(r, 0.74),
            Item::CoffeeTable => b.table(r, 0.42),
            Item::Sofa => b.block(SemanticClass::Sofa, r, 0.0, 0.85),
            Item::Bed => b.block(SemanticClass::Bed, r, 0.0, 0.55),
            Item::Shelf => {
                let top = b.len(1.8, 2.2);
                b.block(SemanticClass::Shelf, r, 0.0, top)
            }
            Item::Cabinet => {
                let top = b.len(0.8, 2.0);
                b.block(SemanticClass::Cabinet, r, 0.0, top)
            }
            Item::Counter => b.block(SemanticClass::Counter, r, 0.0, 0.9),
            Item::Chair => b.block(SemanticClass::Chair, r, 0.0, 0.9),
        }
    }
}

const ITEMS: [Item; 10] = [
    Item::DiningTable,
    Item::DiningTable,
    Item::CoffeeTable,
    Item::Sofa,
    Item::Bed,
    Item::Shelf,
    Item::Shelf,
    Item::Cabinet,
    Item::Counter,
    Item::Chair,
];

fn furnish(b: &mut Builder, room: &Rect) {
    let count = ((area(room) / 5.0).floor() as usize).clamp(1, 5);
    for _ in 0..count {
        let item = b.pick(&ITEMS);
        for _ in 0..15 {
            let (along, depth, at_wall) = item.size(b);
            let Some(r) = place(b, room, along, depth, at_wall) else {
                continue;
            };
            if room.contains_rect(&r) && b.is_clear(&r, FURNITURE_GAP) {
                item.build(b, r);
                b.taken.push(r);
                break;
            }
        }
    }
}

/// A candidate footprint: flush against a random side of the room, or free-standing with a
/// passage all round.
fn place(b: &mut Builder, room: &Rect, along: f64, depth: f64, at_wall: bool) -> Option<Rect> {
    if !at_wall {
        let m = FURNITURE_GAP;
        if room.w() < along + 2.0 * m || room.h() < depth + 2.0 * m {
            return None;
        }
        let x = b.len(room.x0 + m, room.x1 - m - along);
        let y = b.len(room.y0 + m, room.y1 - m - depth);
        return Some(Rect::new(x, y, x + along, y + depth));
    }
    let side = b.pick(&[0u8, 1, 2, 3]);
    let horizontal = side < 2;
    let span = if horizontal { room.w() } else { room.h() };
    if span < along + 0.2 {
        return None;
    }
    let offset = b.len(0.1, span - along - 0.1);
    Some(match side {
        0 => Rect::new(
            room.x0 + offset,
            room.y0,
            room.x0 + offset + along,
            room.y0 + depth,
        ),
        1 => Rect::new(
            room.x0 + offset,
            room.y1 - depth,
            room.x0 + offset + along,
            room.y1,
        ),
        2 => Rect::new(
            room.x0,
            room.y0 + offset,
            room.x0 + depth,
            room.y0 + offset + along,
        ),
        _ => Rect::new(
            room.x1 - depth,
            room.y0 + offset,
            room.x1,
            room.y0 + offset + along,
        ),
    })
}

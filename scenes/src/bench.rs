//! Scene-side performance figures for `xnavdp bench`, each against a baseline measured in
//! the same run (the machines are shared and noisy, so only ratios travel).

use std::time::{Duration, Instant};

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::Serialize;

use crate::astar::{AStar, CostGrid, CostToGo};
use crate::camera::{CameraPose, DepthCamera, Intrinsics};
use crate::grid::RobotMap;
use crate::raycast::SceneRaycaster;
use crate::robot::RobotId;
use crate::spec::SceneKind;
use crate::spec::{Floor, Primitive, SCENE_FORMAT_VERSION, SceneSpec, SemanticClass, Shape};
use crate::split;
use crate::world::SceneWorld;

/// One measured figure and the baseline it is compared with.
#[derive(Clone, Debug, Serialize)]
pub struct Figure {
    pub name: String,
    pub value: f64,
    pub unit: String,
    pub baseline: String,
    pub baseline_value: f64,
    /// `value / baseline_value`.
    pub ratio: f64,
}

impl Figure {
    pub fn new(name: &str, value: f64, unit: &str, baseline: &str, baseline_value: f64) -> Figure {
        Figure {
            name: name.into(),
            value,
            unit: unit.into(),
            baseline: baseline.into(),
            baseline_value,
            ratio: value / baseline_value,
        }
    }
}

/// Calls `f` repeatedly for about `seconds` (at least 3 times); returns calls per second.
pub fn rate(seconds: f64, mut f: impl FnMut()) -> f64 {
    let budget = Duration::from_secs_f64(seconds);
    let start = Instant::now();
    let mut n = 0u64;
    while n < 3 || start.elapsed() < budget {
        f();
        n += 1;
    }
    n as f64 / start.elapsed().as_secs_f64()
}

/// All scene figures; `seconds` per measurement.
pub fn run(seconds: f64) -> Vec<Figure> {
    let mut figures = generation(seconds);
    figures.extend(astar(seconds));
    figures.extend(depth_camera(seconds));
    figures
}

fn generation(seconds: f64) -> Vec<Figure> {
    let home = split::entry("test-home-000").expect("split id");
    let commercial = split::entry("test-commercial-000").expect("split id");
    let mut out = Vec::new();
    for e in [home, commercial] {
        let spec = e.generate();
        let gen_rate = rate(seconds, || {
            std::hint::black_box(e.generate());
        });
        let map_rate = rate(seconds, || {
            std::hint::black_box(RobotMap::build(&spec, RobotId::G1.body()));
        });
        let kind = if e.kind == SceneKind::Home {
            "home"
        } else {
            "commercial"
        };
        out.push(Figure::new(
            &format!("generate {kind} scene ({})", e.id),
            1e6 / gen_rate,
            "µs/scene",
            "build one robot map (occupancy + EDT) of it, µs",
            1e6 / map_rate,
        ));
    }
    out
}

fn astar(seconds: f64) -> Vec<Figure> {
    let spec = split::entry("test-commercial-000")
        .expect("split id")
        .generate();
    let map = RobotMap::build(&spec, RobotId::Dingo.body());
    let grid = CostGrid::from_map(&map);
    let g = map.geometry();
    let free: Vec<usize> = (0..g.len()).filter(|&i| map.free[i]).collect();
    let mut rng = ChaCha8Rng::seed_from_u64(7);
    let mut pick = move || g.cell_of_index(free[rng.random_range(0..free.len())]);
    let mut astar = AStar::new(&grid);
    let queries = rate(seconds, || {
        std::hint::black_box(astar.search(&grid, pick(), pick()));
    });
    let fields = rate(seconds, || {
        std::hint::black_box(CostToGo::from_goal(&grid, pick()));
    });
    vec![Figure::new(
        &format!("A* queries, random free pairs, {} (dingo)", spec.id),
        queries,
        "queries/s",
        "full Dijkstra cost-to-go field from one goal",
        fields,
    )]
}

/// A markdown table of the figures.
pub fn table(figures: &[Figure]) -> String {
    let mut s = String::from(
        "| figure | value | baseline | baseline value | ratio |\n|---|---|---|---|---|\n",
    );
    for f in figures {
        s.push_str(&format!(
            "| {} | {:.4} {} | {} | {:.4} | {:.3} |\n",
            f.name, f.value, f.unit, f.baseline, f.baseline_value, f.ratio
        ));
    }
    s
}

/// Camera poses at random free cells of the robot, facing random directions.
fn poses(map: &RobotMap, n: usize, seed: u64) -> Vec<CameraPose> {
    let g = map.geometry();
    let free: Vec<usize> = (0..g.len()).filter(|&i| map.free[i]).collect();
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    (0..n)
        .map(|_| {
            let [x, y] = g.cell_center(g.cell_of_index(free[rng.random_range(0..free.len())]));
            let yaw = rng.random_range(-std::f64::consts::PI..std::f64::consts::PI);
            CameraPose::mounted(&map.body, x, y, yaw)
        })
        .collect()
}

/// Frames per second of one thread rendering `poses` in turn with `render`.
fn frame_rate(
    seconds: f64,
    camera: &DepthCamera,
    poses: &[CameraPose],
    mut render: impl FnMut(&CameraPose, &mut [f32]),
) -> f64 {
    let mut image = vec![0.0; camera.intrinsics.pixel_count()];
    let mut k = 0;
    rate(seconds, || {
        render(&poses[k % poses.len()], &mut image);
        k += 1;
    })
}

fn depth_camera(seconds: f64) -> Vec<Figure> {
    let spec = split::entry("test-commercial-000")
        .expect("split id")
        .generate();
    let map = RobotMap::build(&spec, RobotId::Dingo.body());
    let poses = poses(&map, 64, 3);
    let caster = SceneRaycaster::new(&spec).expect("generated scenes are valid");
    let world = SceneWorld::new(&spec).expect("generated scenes are valid");
    let mut out = Vec::new();
    for (w, h) in [(64, 48), (160, 90)] {
        let camera = DepthCamera::new(Intrinsics::reference(w, h).expect("valid size"));
        let ours = frame_rate(seconds, &camera, &poses, |p, img| {
            camera.render(&caster, p, img).expect("buffer sized");
        });
        let rapier = frame_rate(seconds, &camera, &poses, |p, img| {
            camera
                .render_with_world(&world, p, img)
                .expect("buffer sized");
        });
        let rays = f64::from(w * h);
        out.push(Figure::new(
            &format!("depth frames/s per core, {w}x{h}, {}", spec.id),
            ours,
            "frames/s",
            "the same frames through rapier's query pipeline",
            rapier,
        ));
        out.push(Figure::new(
            &format!("depth rays/s per core, {w}x{h}, {}", spec.id),
            ours * rays,
            "rays/s",
            "rapier's query pipeline",
            rapier * rays,
        ));
        let mut batch = vec![0.0; camera.intrinsics.pixel_count() * poses.len()];
        let batched = rate(seconds, || {
            camera
                .render_batch(&caster, &poses, &mut batch)
                .expect("buffer sized");
        }) * poses.len() as f64;
        out.push(Figure::new(
            &format!(
                "depth frames/s, batch of {} on all cores, {w}x{h}",
                poses.len()
            ),
            batched,
            "frames/s",
            "one core",
            ours,
        ));
    }
    out.extend(cylinder_cost(seconds));
    out
}

/// Ray cost of cylinders against boxes of the same size, in a hall that is only a pillar
/// grid: the figure the analytic cylinder path exists for.
fn cylinder_cost(seconds: f64) -> Vec<Figure> {
    let pillars = |as_boxes: bool| {
        let mut primitives = Vec::new();
        for i in 0..10 {
            for j in 0..10 {
                let center = [1.5 + 2.0 * f64::from(i), 1.5 + 2.0 * f64::from(j), 1.5];
                let shape = if as_boxes {
                    Shape::Cuboid {
                        center,
                        half_extents: [0.3, 0.3, 1.5],
                        yaw: 0.0,
                    }
                } else {
                    Shape::Cylinder {
                        center,
                        radius: 0.3,
                        half_height: 1.5,
                    }
                };
                primitives.push(Primitive::new(SemanticClass::Pillar, shape));
            }
        }
        SceneSpec {
            format_version: SCENE_FORMAT_VERSION,
            id: if as_boxes { "boxes" } else { "pillars" }.into(),
            kind: SceneKind::Imported,
            seed: 0,
            floor: Floor {
                min: [0.0, 0.0],
                max: [21.0, 21.0],
            },
            primitives,
        }
    };
    let (cyl, boxes) = (pillars(false), pillars(true));
    let map = RobotMap::build(&cyl, RobotId::Dingo.body());
    let poses = poses(&map, 64, 4);
    let camera = DepthCamera::new(Intrinsics::reference(64, 48).expect("valid size"));
    let mut figures = Vec::new();
    let ours = |spec: &SceneSpec| {
        let caster = SceneRaycaster::new(spec).expect("valid scene");
        frame_rate(seconds, &camera, &poses, |p, img| {
            camera.render(&caster, p, img).expect("buffer sized");
        })
    };
    figures.push(Figure::new(
        "our caster: 64x48 frames/s in a 10x10 pillar grid, cylinders",
        ours(&cyl),
        "frames/s",
        "the same grid with square pillars",
        ours(&boxes),
    ));
    let rapier = |spec: &SceneSpec| {
        let world = SceneWorld::new(spec).expect("valid scene");
        frame_rate(seconds, &camera, &poses, |p, img| {
            camera
                .render_with_world(&world, p, img)
                .expect("buffer sized");
        })
    };
    figures.push(Figure::new(
        "rapier: 64x48 frames/s in a 10x10 pillar grid, cylinders",
        rapier(&cyl),
        "frames/s",
        "the same grid with square pillars",
        rapier(&boxes),
    ));
    figures
}

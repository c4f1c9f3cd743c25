//! Scene files and ROS maps on disk: round trips and every kind of bad input.

use std::path::Path;

use xnavdp_scenes::astar::plan;
use xnavdp_scenes::rosmap::{DEFAULT_WALL_HEIGHT, export_map, import_map};
use xnavdp_scenes::split;
use xnavdp_scenes::{RobotId, RobotMap, SceneError, SceneSpec, Shape};

fn expect_err(text: &str) -> SceneError {
    SceneSpec::from_json(text).expect_err("bad scene accepted")
}

#[test]
fn malformed_truncated_and_wrong_version_scenes_are_clear_errors() {
    let good = split::resolve("test-home-001").unwrap().to_json();
    let truncated = &good[..good.len() / 2];
    assert!(matches!(expect_err(truncated), SceneError::Json(_)));
    assert!(
        expect_err(truncated).to_string().contains("line"),
        "the error says where"
    );
    assert!(matches!(expect_err("not json"), SceneError::Json(_)));
    assert!(matches!(expect_err(""), SceneError::Json(_)));
    let v2 = good.replacen("\"format_version\": 1", "\"format_version\": 2", 1);
    let e = expect_err(&v2);
    assert!(
        matches!(
            e,
            SceneError::Version {
                found: 2,
                expected: 1
            }
        ),
        "{e}"
    );
    assert!(e.to_string().contains("version 2"));
    let no_version = good.replacen("\"format_version\": 1,", "", 1);
    assert!(
        expect_err(&no_version)
            .to_string()
            .contains("format_version")
    );
    let unknown_class = good.replacen("\"class\": \"wall\"", "\"class\": \"spaceship\"", 1);
    assert!(expect_err(&unknown_class).to_string().contains("spaceship"));
    let mut negative = split::resolve("test-home-001").unwrap();
    if let Shape::Cuboid { half_extents, .. } = &mut negative.primitives[0].shape {
        half_extents[0] = -0.5;
    }
    let e = expect_err(&negative.to_json());
    assert!(
        matches!(e, SceneError::Invalid(_)) && e.to_string().contains("primitive 0"),
        "{e}"
    );
    let huge = good.replacen("\"center\": [", "\"center\": [1e999, ", 1);
    let e = expect_err(&huge);
    assert!(
        matches!(e, SceneError::Json(_) | SceneError::Invalid(_)),
        "{e}"
    );
    let empty_floor = r#"{"format_version":1,"id":"e","kind":"imported","seed":0,
        "floor":{"min":[0,0],"max":[0,5]},"primitives":[]}"#;
    assert!(expect_err(empty_floor).to_string().contains("floor"));
    let giant_floor = r#"{"format_version":1,"id":"e","kind":"imported","seed":0,
        "floor":{"min":[0,0],"max":[1000,5]},"primitives":[]}"#;
    assert!(expect_err(giant_floor).to_string().contains("at most"));
}

#[test]
fn scene_files_name_themselves_in_errors() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("broken.json");
    std::fs::write(&path, "{\"format_version\": 1, \"id\":").unwrap();
    let e = SceneSpec::load(&path).unwrap_err();
    assert!(e.to_string().contains("broken.json"), "{e}");
    let missing = SceneSpec::load(&dir.path().join("absent.json")).unwrap_err();
    assert!(matches!(missing, SceneError::Io { .. }));
    assert!(split::resolve("train-home-999").is_err());
}

fn write_map(dir: &Path, yaml: &str, pgm: &[u8]) -> std::path::PathBuf {
    std::fs::write(dir.join("m.pgm"), pgm).unwrap();
    let path = dir.join("m.yaml");
    std::fs::write(&path, yaml).unwrap();
    path
}

#[test]
fn ros_map_export_import_round_trip_is_exact() {
    let dir = tempfile::tempdir().unwrap();
    for (id, robot) in [
        ("test-home-002", RobotId::G1),
        ("test-commercial-003", RobotId::Go2),
    ] {
        let spec = split::resolve(id).unwrap();
        let map = RobotMap::build(&spec, robot.body());
        let prefix = dir.path().join(format!("{id}-{robot}"));
        let (_, yaml) = export_map(&map.obstacles, &prefix).unwrap();
        let imported = import_map(&yaml, DEFAULT_WALL_HEIGHT).unwrap();
        let again = RobotMap::build(&imported, robot.body());
        assert_eq!(
            again.geometry(),
            map.geometry(),
            "{id}: grid placement changed"
        );
        assert_eq!(
            again.obstacles.occupied, map.obstacles.occupied,
            "{id}: obstacle cells changed"
        );
        assert!(
            imported.primitives.len() < map.obstacles.occupied.iter().filter(|&&o| o).count() / 2
        );
        // The imported scene survives its own JSON round trip.
        assert_eq!(SceneSpec::from_json(&imported.to_json()).unwrap(), imported);
    }
}

#[test]
fn bad_ros_maps_are_clear_errors() {
    let dir = tempfile::tempdir().unwrap();
    let yaml = "image: m.pgm\nresolution: 0.1\norigin: [0.0, 0.0, 0.0]\nnegate: 0\noccupied_thresh: 0.65\nfree_thresh: 0.196\n";
    let mut short = b"P5\n4 3\n255\n".to_vec();
    short.extend([0u8; 10]);
    let e = import_map(&write_map(dir.path(), yaml, &short), 2.0)
        .unwrap_err()
        .to_string();
    assert!(e.contains("4 x 3") && e.contains("10 bytes"), "{e}");

    let mut good = b"P5\n4 3\n255\n".to_vec();
    good.extend([254u8; 12]);
    let missing = "image: m.pgm\norigin: [0.0, 0.0, 0.0]\noccupied_thresh: 0.65\n";
    let e = import_map(&write_map(dir.path(), missing, &good), 2.0)
        .unwrap_err()
        .to_string();
    assert!(e.contains("resolution"), "{e}");
    let bad_origin = yaml.replace("[0.0, 0.0, 0.0]", "[0.0, 0.0]");
    let e = import_map(&write_map(dir.path(), &bad_origin, &good), 2.0)
        .unwrap_err()
        .to_string();
    assert!(e.contains("origin"), "{e}");
    let e = import_map(&write_map(dir.path(), "{{{", &good), 2.0).unwrap_err();
    assert!(matches!(e, SceneError::RosMap(_)));
    let e = import_map(&write_map(dir.path(), yaml, b"P6\n4 3\n255\n"), 2.0)
        .unwrap_err()
        .to_string();
    assert!(e.contains("magic"), "{e}");
    let e = import_map(&write_map(dir.path(), yaml, b"P5\n4"), 2.0)
        .unwrap_err()
        .to_string();
    assert!(e.contains("header"), "{e}");
    let ascii = b"P2\n2 2\n255\n0 255 255\n";
    let e = import_map(&write_map(dir.path(), yaml, ascii), 2.0)
        .unwrap_err()
        .to_string();
    assert!(e.contains("4 pixels") && e.contains("holds 3"), "{e}");
    let e = import_map(&dir.path().join("absent.yaml"), 2.0).unwrap_err();
    assert!(matches!(e, SceneError::Io { .. }));
    // A valid ASCII map with one occupied corner imports to one wall box.
    let ascii_ok = b"P2\n2 2\n255\n0 255\n255 255\n";
    let spec = import_map(&write_map(dir.path(), yaml, ascii_ok), 2.0).unwrap();
    assert_eq!(spec.primitives.len(), 1);
    let bounds = spec.primitives[0].shape.planar_bounds();
    for (got, want) in bounds.into_iter().zip([0.0, 0.1, 0.1, 0.2]) {
        assert!((got - want).abs() < 1e-12, "{bounds:?}");
    }
}

#[test]
fn points_off_the_map_or_in_obstacles_are_clear_errors() {
    let spec = split::resolve("test-home-000").unwrap();
    let map = RobotMap::build(&spec, RobotId::Dingo.body());
    let g = map.geometry();
    let free = g.cell_center(g.cell_of_index(map.free.iter().position(|&f| f).unwrap()));
    let e = plan(&map, [-5.0, 1.0], free).unwrap_err();
    assert!(matches!(e, SceneError::OffMap { .. }) && e.to_string().contains("outside the map"));
    let e = plan(&map, free, [1.0, 1e6]).unwrap_err();
    assert!(matches!(e, SceneError::OffMap { .. }));
    let e = plan(&map, [f64::NAN, 1.0], free).unwrap_err();
    assert!(matches!(e, SceneError::OffMap { .. }));
    let e = plan(&map, [0.05, 0.05], free).unwrap_err();
    assert!(matches!(e, SceneError::NotFree { .. }), "{e}");
}

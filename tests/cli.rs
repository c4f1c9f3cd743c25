//! The `xnavdp` binary, run as a user runs it.

use std::path::Path;
use std::process::{Command, Output};

fn xnavdp(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_xnavdp"))
        .args(args)
        .output()
        .expect("xnavdp runs")
}

fn stderr(o: &Output) -> String {
    String::from_utf8_lossy(&o.stderr).into_owned()
}

/// The safetensors header's `__metadata__` of a checkpoint.
fn checkpoint_meta(path: &Path) -> serde_json::Value {
    let bytes = std::fs::read(path).unwrap();
    let header = u64::from_le_bytes(bytes[..8].try_into().unwrap()) as usize;
    let meta: serde_json::Value = serde_json::from_slice(&bytes[8..8 + header]).unwrap();
    meta["__metadata__"].clone()
}

#[test]
fn scenes_generate_writes_every_scene_and_an_index() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("scenes");
    let o = xnavdp(&[
        "scenes",
        "generate",
        "--out",
        out.to_str().unwrap(),
        "--split",
        "test",
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let index: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("index.json")).unwrap()).unwrap();
    let scenes = index["scenes"].as_array().unwrap();
    assert_eq!(scenes.len(), 40);
    for s in scenes {
        let file = out.join(s["file"].as_str().unwrap());
        let text = std::fs::read_to_string(&file).unwrap();
        let spec: serde_json::Value = serde_json::from_str(&text).unwrap();
        assert_eq!(spec["id"], s["id"]);
        assert_eq!(
            file.file_name().unwrap().to_str().unwrap(),
            format!("{}.json", s["id"].as_str().unwrap())
        );
    }
    // The files are the scenes the ids name.
    let again = xnavdp(&[
        "scenes",
        "path",
        out.join("test-home-000.json").to_str().unwrap(),
        "--robot",
        "go2",
        "--from",
        "1,1",
        "--to",
        "1,1",
        "--json",
    ]);
    let by_id = xnavdp(&[
        "scenes",
        "path",
        "test-home-000",
        "--robot",
        "go2",
        "--from",
        "1,1",
        "--to",
        "1,1",
        "--json",
    ]);
    assert_eq!(again.stdout, by_id.stdout);
    assert_eq!(again.stderr, by_id.stderr);

    let bad = xnavdp(&[
        "scenes",
        "generate",
        "--out",
        out.to_str().unwrap(),
        "--split",
        "val",
    ]);
    assert_eq!(bad.status.code(), Some(1));
    assert!(stderr(&bad).contains("unknown split"));
}

/// A free start and goal of the robot in the scene, read back from `scenes episodes`.
fn episode(scene: &str, robot: &str) -> ([f64; 2], [f64; 2]) {
    let o = xnavdp(&[
        "scenes", "episodes", scene, "--robot", robot, "--count", "1",
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let v: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    let p = |k: &str| [v[0][k][0].as_f64().unwrap(), v[0][k][1].as_f64().unwrap()];
    (p("start"), p("goal"))
}

#[test]
fn scenes_path_prints_json_or_fails_clearly() {
    let (s, g) = episode("test-commercial-001", "dingo");
    let from = format!("{},{}", s[0], s[1]);
    let to = format!("{},{}", g[0], g[1]);
    let o = xnavdp(&[
        "scenes",
        "path",
        "test-commercial-001",
        "--robot",
        "wheeled",
        "--from",
        &from,
        "--to",
        &to,
        "--json",
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let v: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    let path = v["path"].as_array().unwrap();
    assert!(
        v["cost"].as_f64().unwrap() >= v["length_m"].as_f64().unwrap() * 10.0 - 1e-6,
        "cost is per cell, ≥ 1 each"
    );
    let first = [path[0][0].as_f64().unwrap(), path[0][1].as_f64().unwrap()];
    assert!((first[0] - s[0]).abs() < 0.051 && (first[1] - s[1]).abs() < 0.051);

    let off = xnavdp(&[
        "scenes",
        "path",
        "test-commercial-001",
        "--robot",
        "dingo",
        "--from",
        "-3,1",
        "--to",
        &to,
        "--json",
    ]);
    assert_eq!(off.status.code(), Some(1));
    assert!(stderr(&off).contains("outside the map"), "{}", stderr(&off));
    let wall = xnavdp(&[
        "scenes",
        "path",
        "test-commercial-001",
        "--robot",
        "dingo",
        "--from",
        "0.05,0.05",
        "--to",
        &to,
        "--json",
    ]);
    assert_eq!(wall.status.code(), Some(1));
    assert!(stderr(&wall).contains("free space"), "{}", stderr(&wall));
    let robot = xnavdp(&[
        "scenes",
        "path",
        "test-commercial-001",
        "--robot",
        "drone",
        "--from",
        &from,
        "--to",
        &to,
    ]);
    assert_eq!(robot.status.code(), Some(1));
    assert!(stderr(&robot).contains("unknown robot"));
    let scene = xnavdp(&[
        "scenes",
        "path",
        "test-garage-001",
        "--robot",
        "g1",
        "--from",
        &from,
        "--to",
        &to,
    ]);
    assert_eq!(scene.status.code(), Some(1));
    assert!(stderr(&scene).contains("unknown scene"));
    let point = xnavdp(&[
        "scenes",
        "path",
        "test-home-001",
        "--robot",
        "g1",
        "--from",
        "1;2",
        "--to",
        &to,
    ]);
    assert!(!point.status.success());
    assert!(stderr(&point).contains("X,Y"));
}

#[test]
fn unreachable_goal_is_exit_1() {
    let dir = tempfile::tempdir().unwrap();
    // Two rooms with no door between them.
    let scene = r#"{"format_version":1,"id":"closed","kind":"imported","seed":0,
      "floor":{"min":[0,0],"max":[6,3]},
      "primitives":[{"class":"wall","type":"cuboid","center":[3,1.5,1],"half_extents":[0.1,1.5,1],"yaw":0,"color":[0,0,0]}]}"#;
    let file = dir.path().join("closed.json");
    std::fs::write(&file, scene).unwrap();
    let o = xnavdp(&[
        "scenes",
        "path",
        file.to_str().unwrap(),
        "--robot",
        "g1",
        "--from",
        "1,1.5",
        "--to",
        "5,1.5",
        "--json",
    ]);
    assert_eq!(o.status.code(), Some(1));
    assert!(stderr(&o).contains("no path"), "{}", stderr(&o));
}

#[test]
fn show_export_and_import_round_trip_through_files() {
    let dir = tempfile::tempdir().unwrap();
    let d = |name: &str| dir.path().join(name).to_str().unwrap().to_string();
    let (s, g) = episode("train-home-004", "g1");
    let path = format!("{},{}:{},{}", s[0], s[1], g[0], g[1]);
    let o = xnavdp(&[
        "scenes",
        "show",
        "train-home-004",
        "--png",
        &d("home.png"),
        "--robot",
        "humanoid",
        "--path",
        &path,
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let png = std::fs::read(d("home.png")).unwrap();
    assert_eq!(&png[1..4], b"PNG");

    let o = xnavdp(&[
        "scenes",
        "export-map",
        "train-home-004",
        "--robot",
        "g1",
        "--out",
        &d("map"),
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(Path::new(&d("map.pgm")).exists());
    let o = xnavdp(&[
        "scenes",
        "import-map",
        "--yaml",
        &d("map.yaml"),
        "--out",
        &d("imported.json"),
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let o = xnavdp(&[
        "scenes",
        "export-map",
        &d("imported.json"),
        "--robot",
        "g1",
        "--out",
        &d("again"),
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let pixels = |f: &str| {
        let b = std::fs::read(d(f)).unwrap();
        // Skip the four header lines of our own PGM writer.
        let mut newlines = 0;
        let start = b.iter().position(|&c| {
            newlines += usize::from(c == b'\n');
            newlines == 4
        });
        b[start.unwrap() + 1..].to_vec()
    };
    assert_eq!(
        pixels("map.pgm"),
        pixels("again.pgm"),
        "export → import → export changed the map"
    );

    let broken = dir.path().join("broken.json");
    std::fs::write(&broken, "{\"format_version\": 1, \"id\": \"x\", ").unwrap();
    let o = xnavdp(&[
        "scenes",
        "show",
        broken.to_str().unwrap(),
        "--png",
        &d("x.png"),
    ]);
    assert_eq!(o.status.code(), Some(1));
    assert!(stderr(&o).contains("broken.json"), "{}", stderr(&o));
}

#[test]
fn serve_answers_a_navdp_client_and_refuses_a_bad_checkpoint() {
    use std::io::{BufRead, BufReader};
    use xnavdp_deploy::server::client::NavdpClient;
    let checkpoint =
        Path::new(env!("CARGO_MANIFEST_DIR")).join("checkpoints/navdp-tiny.safetensors");
    let mut child = Command::new(env!("CARGO_BIN_EXE_xnavdp"))
        .args([
            "serve",
            "--checkpoint",
            checkpoint.to_str().unwrap(),
            "--bind",
            "127.0.0.1:0",
        ])
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::null())
        .spawn()
        .unwrap();
    let mut line = String::new();
    BufReader::new(child.stdout.take().unwrap())
        .read_line(&mut line)
        .unwrap();
    let addr = line
        .trim()
        .strip_prefix("listening on http://")
        .unwrap_or_else(|| panic!("{line}"));
    let client = NavdpClient::new(addr.parse().unwrap());
    let k = [[57.6, 0.0, 32.0], [0.0, 57.6, 24.0], [0.0, 0.0, 1.0]];
    let reset = client.reset(k, 1).unwrap();
    assert_eq!(reset.status, 200, "{:?}", reset.body);
    assert_eq!(reset.body["embodiment"], "dingo");
    let metrics = client.send("GET", "/metrics", None, b"").unwrap();
    assert_eq!(metrics.body["endpoints"]["/navigator_reset"]["requests"], 1);
    child.kill().unwrap();
    child.wait().unwrap();

    let dir = tempfile::tempdir().unwrap();
    let broken = dir.path().join("broken.safetensors");
    std::fs::write(&broken, b"not a checkpoint").unwrap();
    let o = xnavdp(&[
        "serve",
        "--checkpoint",
        broken.to_str().unwrap(),
        "--bind",
        "127.0.0.1:0",
    ]);
    assert_eq!(o.status.code(), Some(1));
    assert!(stderr(&o).contains("broken.safetensors"), "{}", stderr(&o));
}

#[test]
fn env_oracle_writes_a_report_with_rates_in_unit_range() {
    let dir = tempfile::tempdir().unwrap();
    let json = dir.path().join("oracle.json");
    let o = xnavdp(&[
        "env",
        "oracle",
        "--robot",
        "quadruped",
        "--split",
        "train",
        "--episodes",
        "3",
        "--seed",
        "2",
        "--json",
        json.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let v: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
    for key in ["sr", "spl"] {
        let x = v[key].as_f64().unwrap();
        assert!((0.0..=1.0).contains(&x), "{key} = {x}");
    }
    assert_eq!(v["episodes"], 3);
    assert!(v["mean_return"].is_number() && v["collisions_per_episode"].is_number());
    for term in [
        "living",
        "arrival",
        "collision",
        "immobility",
        "stability",
        "progress",
    ] {
        assert!(v["reward_terms"][term].is_number(), "{term}");
    }
    let bad = xnavdp(&["env", "oracle", "--robot", "tank", "--episodes", "1"]);
    assert_eq!(bad.status.code(), Some(1));
    assert!(stderr(&bad).contains("unknown robot"));
}

#[test]
fn mpc_tracks_a_chunk_file_and_rejects_bad_ones() {
    let dir = tempfile::tempdir().unwrap();
    let chunk = dir.path().join("chunk.json");
    let points: Vec<[f64; 2]> = (1..=24).map(|k| [0.1 * k as f64, 0.0]).collect();
    std::fs::write(
        &chunk,
        serde_json::json!({ "waypoints": points }).to_string(),
    )
    .unwrap();
    for (robot, n) in [("dingo", 30), ("g1", 75)] {
        let o = xnavdp(&[
            "mpc",
            "--robot",
            robot,
            "--chunk",
            chunk.to_str().unwrap(),
            "--json",
        ]);
        assert!(o.status.success(), "{}", stderr(&o));
        let v: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
        let controls = v["controls"].as_array().unwrap();
        assert_eq!(controls.len(), n);
        assert_eq!(v["states"].as_array().unwrap().len(), n + 1);
        for u in controls {
            let (vel, w) = (u["v"].as_f64().unwrap(), u["w"].as_f64().unwrap());
            assert!(vel.abs() <= 0.5 + 1e-9 && w.abs() <= 0.5 + 1e-9);
            assert!(w.abs() < 1e-6, "a straight chunk needs no turning");
        }
        assert!(v["cost"].as_f64().unwrap() >= 0.0);
    }
    for (text, needle) in [
        (r#"{"waypoints": [[0.5, 0.0]]}"#, "waypoint"),
        (r#"{"waypoints": [[0.5, 0.0], [1.0, "x"]]}"#, "waypoints"),
        (r#"{"points": []}"#, "waypoints"),
        ("not json", "waypoints"),
    ] {
        std::fs::write(&chunk, text).unwrap();
        let o = xnavdp(&[
            "mpc",
            "--robot",
            "go2",
            "--chunk",
            chunk.to_str().unwrap(),
            "--json",
        ]);
        assert_eq!(o.status.code(), Some(1), "{text}");
        assert!(stderr(&o).contains(needle), "{text}: {}", stderr(&o));
    }
    let o = xnavdp(&[
        "mpc",
        "--robot",
        "go2",
        "--chunk",
        dir.path().join("absent.json").to_str().unwrap(),
    ]);
    assert_eq!(o.status.code(), Some(1));
    assert!(stderr(&o).contains("cannot read"));
    // A log filter that does not parse is named and replaced by the default, not fatal.
    let o = Command::new(env!("CARGO_BIN_EXE_xnavdp"))
        .args(["mpc", "--robot", "go2", "--chunk", chunk.to_str().unwrap()])
        .env("XNAVDP_LOG", "xnavdp=[loud")
        .output()
        .unwrap();
    assert!(
        stderr(&o).contains("XNAVDP_LOG=\"xnavdp=[loud\" is not a log filter"),
        "{}",
        stderr(&o)
    );
}

#[test]
fn eval_resumes_from_its_journal_without_running_the_finished_jobs_again() {
    let dir = tempfile::tempdir().unwrap();
    // With --trace, the journal keeps the episodes' traces for the resumed run's pictures.
    let eval = |json: &Path, seed: &str, resume: bool| {
        let trace = json.with_extension("trace");
        let mut args = vec![
            "eval",
            "--trace",
            trace.to_str().unwrap(),
            "--oracle",
            "--robots",
            "dingo,g1",
            "--episodes-per-scene",
            "1",
            "--scenes",
            "1",
            "--seed",
            seed,
            "--json",
            json.to_str().unwrap(),
        ];
        if resume {
            args.push("--resume");
        }
        xnavdp(&args)
    };
    let report = |json: &Path| -> serde_json::Value {
        serde_json::from_str(&std::fs::read_to_string(json).unwrap()).unwrap()
    };
    let whole = dir.path().join("whole.json");
    let o = eval(&whole, "3", false);
    assert!(o.status.success(), "{}", stderr(&o));
    // A header and one line per scene × robot job.
    let journal = std::fs::read_to_string(dir.path().join("whole.jobs.jsonl")).unwrap();
    let lines: Vec<&str> = journal.lines().collect();
    assert_eq!(lines.len(), 1 + 4, "{journal}");

    // Stopped after two jobs, killed while writing the third. The first job's episode is
    // altered, so a report that shows the change read it rather than ran it again.
    let mut first: serde_json::Value = serde_json::from_str(lines[1]).unwrap();
    let success = first["outcomes"][0]["success"].as_bool().unwrap();
    first["outcomes"][0]["success"] = (!success).into();
    let stopped = dir.path().join("stopped.json");
    let cut = &lines[3][..lines[3].len() / 2];
    std::fs::write(
        dir.path().join("stopped.jobs.jsonl"),
        format!("{}\n{first}\n{}\n{cut}", lines[0], lines[2]),
    )
    .unwrap();
    let o = eval(&stopped, "3", true);
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(
        stderr(&o).contains("resuming: 2 of 4 jobs done"),
        "{}",
        stderr(&o)
    );
    let (a, b) = (report(&whole), report(&stopped));
    let successes = |r: &serde_json::Value| r["overall"]["successes"].as_i64().unwrap();
    assert_eq!(successes(&b) - successes(&a), if success { -1 } else { 1 });
    // Everything the altered episode does not touch is the uninterrupted run's.
    assert_eq!(a["robots"]["humanoid"], b["robots"]["humanoid"]);
    assert_eq!(a["config"], b["config"]);
    let resumed = std::fs::read_to_string(dir.path().join("stopped.jobs.jsonl")).unwrap();
    assert_eq!(
        resumed.lines().count(),
        1 + 4,
        "the cut line is replaced: {resumed}"
    );
    let pictures = |run: &str| std::fs::read_dir(dir.path().join(run)).unwrap().count();
    assert_eq!((pictures("whole.trace"), pictures("stopped.trace")), (4, 4));
    // Killed after a whole record but before its newline: the record counts, the next
    // one starts on a line of its own.
    let later = dir.path().join("later.json");
    std::fs::write(
        dir.path().join("later.jobs.jsonl"),
        format!("{}\n{}", lines[0], lines[1]),
    )
    .unwrap();
    let o = eval(&later, "3", true);
    assert!(
        stderr(&o).contains("resuming: 1 of 4 jobs done"),
        "{}",
        stderr(&o)
    );
    assert_eq!(report(&later), a);
    let journal = std::fs::read_to_string(dir.path().join("later.jobs.jsonl")).unwrap();
    assert_eq!(journal.lines().count(), 1 + 4, "{journal}");

    // Another evaluation's journal, and a damaged line, are refused with what they are.
    let o = eval(&stopped, "4", true);
    assert_eq!(o.status.code(), Some(1));
    assert!(
        stderr(&o).contains("journal of another evaluation"),
        "{}",
        stderr(&o)
    );
    let broken = format!("{}\n{{\"scene\": 7}}\n{}\n", lines[0], lines[2]);
    std::fs::write(dir.path().join("stopped.jobs.jsonl"), broken).unwrap();
    let o = eval(&stopped, "3", true);
    assert_eq!(o.status.code(), Some(1));
    assert!(
        stderr(&o).contains("stopped.jobs.jsonl line 2"),
        "{}",
        stderr(&o)
    );
    let o = eval(&dir.path().join("never.json"), "3", true);
    assert_eq!(o.status.code(), Some(1));
    assert!(stderr(&o).contains("never.jobs.jsonl"), "{}", stderr(&o));
}

#[test]
fn eval_writes_the_paper_table_for_the_oracle() {
    let dir = tempfile::tempdir().unwrap();
    let (json, md) = (dir.path().join("eval.json"), dir.path().join("eval.md"));
    let o = xnavdp(&[
        "eval",
        "--oracle",
        "--split",
        "test",
        "--robots",
        "wheeled,g1",
        "--episodes-per-scene",
        "1",
        "--scenes",
        "1",
        "--seed",
        "3",
        "--json",
        json.to_str().unwrap(),
        "--markdown",
        md.to_str().unwrap(),
        "--trace",
        dir.path().join("trace").to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    // One picture per episode, named by scene, robot, episode and end cause, with the
    // driven path (blue) and the committed chunks (orange) drawn.
    let mut pictures: Vec<_> = std::fs::read_dir(dir.path().join("trace"))
        .unwrap()
        .map(|e| e.unwrap().path())
        .collect();
    pictures.sort();
    assert_eq!(pictures.len(), 4, "{pictures:?}");
    for png in &pictures {
        let name = png.file_name().unwrap().to_str().unwrap();
        assert!(
            name.starts_with("test-") && (name.contains("-dingo-0-") || name.contains("-g1-0-")),
            "{name}"
        );
        let mut reader =
            png::Decoder::new(std::io::BufReader::new(std::fs::File::open(png).unwrap()))
                .read_info()
                .unwrap();
        let mut rgb = vec![0; reader.output_buffer_size().unwrap()];
        reader.next_frame(&mut rgb).unwrap();
        let count = |c: [u8; 3]| rgb.chunks(3).filter(|p| *p == c).count();
        // A robot that barely moved may have its short path under the start and end dots.
        let path_px = if name.ends_with("-success.png") {
            20
        } else {
            0
        };
        assert!(
            count([30, 80, 220]) >= path_px && count([240, 140, 20]) > 20,
            "{name}: path {} px, chunks {} px",
            count([30, 80, 220]),
            count([240, 140, 20])
        );
    }
    // A --trace folder that cannot be made fails before any episode runs.
    let blocker = dir.path().join("a-file");
    std::fs::write(&blocker, b"x").unwrap();
    let bad = xnavdp(&[
        "eval",
        "--oracle",
        "--trace",
        blocker.join("trace").to_str().unwrap(),
    ]);
    assert!(!bad.status.success());
    assert!(
        stderr(&bad).contains("--trace: cannot create") && !stderr(&bad).contains("1/"),
        "{}",
        stderr(&bad)
    );
    // Without a terminal, progress is a line per job here (two scenes, two robots).
    for line in [
        "1/4 scene × robot jobs (25 %)",
        "4/4 scene × robot jobs (100 %)",
    ] {
        assert!(stderr(&o).contains(line), "{line}: {}", stderr(&o));
    }
    let v: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
    let sr = v["overall"]["sr"].as_f64().unwrap();
    assert!((0.0..=1.0).contains(&sr) && v["overall"]["spl"].as_f64().unwrap() <= sr + 1e-12);
    assert_eq!(v["overall"]["episodes"], 4);
    assert!(
        v["robots"]["wheeled"]["home"]["sr"].is_number()
            && v["robots"]["humanoid"]["commercial"]["sr"].is_number()
    );
    let table = std::fs::read_to_string(&md).unwrap();
    assert!(
        table.contains("Overall SR") && table.contains("Humanoid Home SR"),
        "{table}"
    );

    let missing = xnavdp(&["eval", "--checkpoint", "absent.safetensors"]);
    assert_eq!(missing.status.code(), Some(1));
    assert!(
        stderr(&missing).contains("absent.safetensors"),
        "{}",
        stderr(&missing)
    );
    let bad = xnavdp(&[
        "eval",
        "--oracle",
        "--latency",
        "0.25",
        "--scenes",
        "1",
        "--episodes-per-scene",
        "1",
        "--robots",
        "dingo",
    ]);
    assert_eq!(bad.status.code(), Some(1));
    assert!(stderr(&bad).contains("control steps"), "{}", stderr(&bad));
    // A user's embodiment file is checked before any episode runs, and named when bad.
    let file = dir.path().join("dingo-variant.toml");
    std::fs::write(&file, "id = \"dingo\"\nmass = -1.0\n").unwrap();
    let bad = xnavdp(&["eval", "--oracle", "--embodiment", file.to_str().unwrap()]);
    assert_eq!(bad.status.code(), Some(1));
    assert!(
        stderr(&bad).contains("--embodiment") && stderr(&bad).contains("dingo-variant.toml"),
        "{}",
        stderr(&bad)
    );
    // A bad --virtual-camera is refused by name before anything loads.
    let bad = xnavdp(&[
        "eval",
        "--checkpoint",
        "absent.safetensors",
        "--virtual-camera",
        "spot=0.1",
    ]);
    assert_eq!(bad.status.code(), Some(2));
    assert!(
        stderr(&bad).contains("--virtual-camera") && stderr(&bad).contains("spot"),
        "{}",
        stderr(&bad)
    );
    // The held-out train scenes of pretraining exist only on the train split.
    for split in ["test", "train"] {
        let every = if split == "test" { "8" } else { "0" };
        let o = xnavdp(&[
            "eval",
            "--oracle",
            "--split",
            split,
            "--held-out-every",
            every,
        ]);
        assert_eq!(o.status.code(), Some(1), "{split}");
        assert!(
            stderr(&o).contains("--held-out-every needs"),
            "{}",
            stderr(&o)
        );
    }
}

#[test]
fn pretrain_writes_data_checkpoint_and_loss_curve_and_can_rerun_from_the_data() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("tiny.safetensors");
    let o = xnavdp(&[
        "pretrain",
        "--preset",
        "quick",
        "--out",
        out.to_str().unwrap(),
        "--steps",
        "4",
        "--max-scenes",
        "1",
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    // One scene: its progress line, then how many poses each scene kind gave.
    for line in ["1/1 scenes (100 %)", "home ", " poses from 1 scenes ("] {
        assert!(stderr(&o).contains(line), "{line}: {}", stderr(&o));
    }
    let data = dir.path().join("tiny.data.safetensors");
    assert!(out.exists() && data.exists());
    let csv = std::fs::read_to_string(dir.path().join("tiny.loss.csv")).unwrap();
    assert_eq!(csv.lines().count(), 1 + 4);
    assert_eq!(csv.lines().next(), Some("step,denoise,score"));
    let png = std::fs::read(dir.path().join("tiny.loss.png")).unwrap();
    assert_eq!(&png[1..4], b"PNG");
    let meta = checkpoint_meta(&out);
    assert_eq!(meta["format"], "xnavdp-checkpoint");
    let parts = meta["parts"].as_str().unwrap();
    assert!(parts.contains("base") && parts.contains("score"), "{parts}");

    let again = dir.path().join("again.safetensors");
    let o = xnavdp(&[
        "pretrain",
        "--out",
        again.to_str().unwrap(),
        "--data",
        data.to_str().unwrap(),
        "--steps",
        "2",
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    // Longer training from a checkpoint, its config changed by --set, saved within the round.
    let longer = dir.path().join("longer.safetensors");
    let pretrain_from = |extra: &[&str]| {
        let mut args = vec![
            "pretrain",
            "--out",
            longer.to_str().unwrap(),
            "--data",
            data.to_str().unwrap(),
            "--init",
            out.to_str().unwrap(),
        ];
        args.extend_from_slice(extra);
        xnavdp(&args)
    };
    let o = pretrain_from(&[
        "--steps",
        "4",
        "--checkpoint-every",
        "3",
        "--set",
        "train.batch=2",
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(
        stderr(&o).contains("starting from the weights of"),
        "{}",
        stderr(&o)
    );
    let step3 = dir
        .path()
        .join("longer.pretrain/round-000.step-000003.safetensors");
    assert!(step3.exists() && longer.exists());
    let state = std::fs::read_to_string(dir.path().join("longer.pretrain/state.json")).unwrap();
    assert!(state.contains("\"batch\": 2"), "{state}");
    for (extra, message) in [
        (
            &["--set", "train.bacth=2"][..],
            "does not give a valid config",
        ),
        (
            &["--set", "policy.d_model=96"][..],
            "the model is the checkpoint's",
        ),
        (&["--checkpoint-every", "0"][..], "at least 1 step"),
    ] {
        let o = pretrain_from(extra);
        assert_eq!(o.status.code(), Some(1), "{extra:?}");
        assert!(stderr(&o).contains(message), "{extra:?}: {}", stderr(&o));
    }
    let o = xnavdp(&[
        "pretrain",
        "--out",
        longer.to_str().unwrap(),
        "--resume",
        "--set",
        "train.batch=8",
    ]);
    assert_eq!(o.status.code(), Some(1));
    assert!(stderr(&o).contains("a resumed run keeps"), "{}", stderr(&o));
    std::fs::write(&data, b"truncated").unwrap();
    let o = xnavdp(&[
        "pretrain",
        "--out",
        again.to_str().unwrap(),
        "--data",
        data.to_str().unwrap(),
        "--steps",
        "2",
    ]);
    assert_eq!(o.status.code(), Some(1));
    assert!(
        stderr(&o).contains("not a safetensors file"),
        "{}",
        stderr(&o)
    );
    // The checkpoint drives the closed loop.
    let json = dir.path().join("eval.json");
    let o = xnavdp(&[
        "eval",
        "--checkpoint",
        out.to_str().unwrap(),
        "--scenes",
        "1",
        "--episodes-per-scene",
        "1",
        "--robots",
        "go2",
        "--candidates",
        "3",
        "--json",
        json.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(
        stderr(&o).contains("(best of 3 samples by its filtering score)"),
        "{}",
        stderr(&o)
    );
    let v: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
    assert_eq!(v["overall"]["episodes"], 2);
    let none = xnavdp(&[
        "eval",
        "--checkpoint",
        out.to_str().unwrap(),
        "--candidates",
        "0",
    ]);
    assert_eq!(none.status.code(), Some(1));
    assert!(
        stderr(&none).contains("--candidates must be 1 to 256, got 0"),
        "{}",
        stderr(&none)
    );
    for bad in ["3", "2,0", "two,1"] {
        let o = xnavdp(&[
            "eval",
            "--checkpoint",
            out.to_str().unwrap(),
            "--pick",
            "lookahead",
            "--lookahead",
            bad,
        ]);
        assert_eq!(o.status.code(), Some(2), "{bad}: {}", stderr(&o));
        assert!(
            stderr(&o).contains("expected DECISIONS,SAMPLES"),
            "{bad}: {}",
            stderr(&o)
        );
    }
    let o = xnavdp(&[
        "pretrain",
        "--preset",
        "huge",
        "--out",
        again.to_str().unwrap(),
    ]);
    assert_eq!(o.status.code(), Some(1));
    assert!(stderr(&o).contains("unknown preset"));
}

#[test]
fn pretrain_runs_dagger_rounds_and_resumes_after_the_last_finished_one() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("d.safetensors");
    let out_s = out.to_str().unwrap();
    let o = xnavdp(&["pretrain", "--out", out_s, "--resume"]);
    assert_eq!(o.status.code(), Some(1));
    assert!(stderr(&o).contains("nothing to resume"), "{}", stderr(&o));
    let o = xnavdp(&[
        "pretrain",
        "--out",
        out_s,
        "--steps",
        "3",
        "--max-scenes",
        "1",
        "--episodes-per-scene",
        "1",
        "--dagger-rounds",
        "1",
        "--dagger-envs",
        "1",
        "--steps-per-round",
        "2",
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(stderr(&o).contains("round 1: β 0.500"), "{}", stderr(&o));
    let work = dir.path().join("d.pretrain");
    let shard = work.join("data-001.safetensors");
    assert!(shard.exists() && work.join("round-001.safetensors").exists());
    // Two more rounds from where it stopped, with the run's own config.
    let o = xnavdp(&[
        "pretrain",
        "--out",
        out_s,
        "--resume",
        "--dagger-rounds",
        "2",
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(
        stderr(&o).contains("resuming after round 1 (step 5"),
        "{}",
        stderr(&o)
    );
    let rounds = std::fs::read_to_string(dir.path().join("d.rounds.csv")).unwrap();
    let ids: Vec<&str> = rounds
        .lines()
        .skip(1)
        .map(|l| l.split(',').next().unwrap())
        .collect();
    assert_eq!(ids, ["0", "1", "2"]);
    let losses = std::fs::read_to_string(dir.path().join("d.loss.csv")).unwrap();
    assert_eq!(losses.lines().count(), 1 + 3 + 2 + 2);
    assert_eq!(losses.lines().last().unwrap().split(',').next(), Some("6"));
    let png = std::fs::read(dir.path().join("d.rounds.png")).unwrap();
    assert_eq!(&png[1..4], b"PNG");
    // A damaged shard stops a resume with its name.
    let bytes = std::fs::read(&shard).unwrap();
    std::fs::write(&shard, &bytes[..bytes.len() / 2]).unwrap();
    let o = xnavdp(&[
        "pretrain",
        "--out",
        out_s,
        "--resume",
        "--dagger-rounds",
        "3",
    ]);
    assert_eq!(o.status.code(), Some(1));
    assert!(
        stderr(&o).contains("data-001.safetensors"),
        "{}",
        stderr(&o)
    );
}

#[test]
fn pretrain_killed_within_a_round_resumes_to_the_weights_and_losses_of_a_run_that_never_stopped() {
    let dir = tempfile::tempdir().unwrap();
    // Segments of 40 steps; a resume point after every call of the trainer (25 steps) and at
    // every segment's end, so the first one (step 25) lies within a segment's stream.
    let pretrain = |out: &Path| {
        let mut c = Command::new(env!("CARGO_BIN_EXE_xnavdp"));
        c.args(["pretrain", "--out", out.to_str().unwrap()])
            .args([
                "--steps",
                "60",
                "--max-scenes",
                "1",
                "--episodes-per-scene",
                "1",
            ])
            .args(["--dagger-rounds", "0", "--checkpoint-every", "40"])
            .args(["--set", "resume_every_s=0"])
            .env("RAYON_NUM_THREADS", "1")
            .env("CANDLE_NUM_THREADS", "1");
        c
    };
    let whole = dir.path().join("whole.safetensors");
    let o = pretrain(&whole).output().unwrap();
    assert!(o.status.success(), "{}", stderr(&o));

    let stopped = dir.path().join("stopped.safetensors");
    let state = dir.path().join("stopped.pretrain/state.json");
    let mut child = pretrain(&stopped)
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::null())
        .spawn()
        .unwrap();
    while !state.exists() {
        assert!(
            child.try_wait().unwrap().is_none(),
            "ended before its first resume point"
        );
        std::thread::sleep(std::time::Duration::from_millis(2));
    }
    child.kill().unwrap();
    child.wait().unwrap();
    let saved: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&state).unwrap()).unwrap();
    let at = saved["partial"]["steps"].as_u64().unwrap();
    assert!(
        at == 25 || at == 40,
        "stopped within the round, at step {at}"
    );
    assert!(!stopped.exists(), "killed before the round's end");

    let o = xnavdp(&["pretrain", "--out", stopped.to_str().unwrap(), "--resume"]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(
        stderr(&o).contains(&format!("resuming round 0 at its step {at}")),
        "{}",
        stderr(&o)
    );
    // The same weights (the tensors after the header) and the same loss of every step.
    let tensors = |path: &Path| {
        let bytes = std::fs::read(path).unwrap();
        let header = u64::from_le_bytes(bytes[..8].try_into().unwrap()) as usize;
        bytes[8 + header..].to_vec()
    };
    assert!(
        tensors(&stopped) == tensors(&whole),
        "the resumed run's weights differ"
    );
    let losses = |out: &Path| std::fs::read_to_string(out.with_extension("loss.csv")).unwrap();
    assert_eq!(losses(&stopped).lines().count(), 1 + 60);
    assert_eq!(losses(&stopped), losses(&whole));
    // The segment checkpoints are kept; the resume point is gone once the round is done.
    let work: Vec<String> = std::fs::read_dir(dir.path().join("stopped.pretrain"))
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    assert!(
        work.contains(&"round-000.step-000040.safetensors".to_string()),
        "{work:?}"
    );
    assert!(!work.iter().any(|f| f.starts_with("resume-")), "{work:?}");
    // A resumed run keeps its segments: the minibatches depend on them.
    let o = xnavdp(&[
        "pretrain",
        "--out",
        stopped.to_str().unwrap(),
        "--resume",
        "--checkpoint-every",
        "7",
    ]);
    assert_eq!(o.status.code(), Some(1));
    assert!(stderr(&o).contains("keeps its segments"), "{}", stderr(&o));
}

#[test]
fn probe_critic_reports_a_deterministic_ranking_and_the_filtering_score_alone_of_a_base() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let trained = root.join("checkpoints/xnavdp-tiny-2x-quick.safetensors");
    let dir = tempfile::tempdir().unwrap();
    // One home and one commercial scene, Dingo, one env.
    let probe = |checkpoint: &Path, decisions: &str, json: &Path| {
        xnavdp(&[
            "probe-critic",
            "--checkpoint",
            checkpoint.to_str().unwrap(),
            "--scenes",
            "1",
            "--robots",
            "dingo",
            "--envs",
            "1",
            "--decisions",
            decisions,
            "--json",
            json.to_str().unwrap(),
        ])
    };
    let run = |json: &Path| {
        let o = probe(&trained, "3", json);
        assert!(o.status.success(), "{}", stderr(&o));
        std::fs::read_to_string(json).unwrap()
    };
    let (a, b) = (
        run(&dir.path().join("a.json")),
        run(&dir.path().join("b.json")),
    );
    assert_eq!(a, b, "same config, same probe");
    let v: serde_json::Value = serde_json::from_str(&a).unwrap();
    let r = &v["report"];
    // One home and one commercial scene, one env, three oracle decisions each.
    let states = r["states"].as_u64().unwrap();
    assert!((1..=6).contains(&states), "{r}");
    for key in ["rho_q", "rho_filter"] {
        assert!(r[key].as_f64().unwrap().abs() <= 1.0, "{key}: {r}");
    }
    for key in ["oracle_above_q", "oracle_above_filter", "blocked"] {
        assert!(
            (0.0..=1.0).contains(&r[key].as_f64().unwrap()),
            "{key}: {r}"
        );
    }
    // The oracle follows the least-cost path: its chunks gain ground on the cost-to-go.
    assert!(r["progress_oracle"].as_f64().unwrap() > 2.0, "{r}");
    // The policy's candidates differ in how far they get.
    assert!(r["progress_spread"].as_f64().unwrap() > 0.0, "{r}");

    // A base checkpoint has no critic: the filtering score's figures only.
    let pretrained = root.join("checkpoints/navdp-tiny.safetensors");
    let json = dir.path().join("base.json");
    let o = probe(&pretrained, "2", &json);
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(
        stderr(&o).contains("2/2 scene × robot jobs (100 %)"),
        "{}",
        stderr(&o)
    );
    assert!(
        stderr(&o).contains("no critic in this checkpoint"),
        "{}",
        stderr(&o)
    );
    let v: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
    let r = &v["report"];
    assert!(r["rho_q"].is_null() && r["q_spread"].is_null(), "{r}");
    assert!(r["rho_filter"].as_f64().unwrap().abs() <= 1.0, "{r}");
    // The head's label measures progress along the chunk too: on these 4 states it ranks
    // with the probe's Δ (0.21) where the untrained head does not.
    assert!(r["rho_label"].as_f64().unwrap() > 0.0, "{r}");
}

#[test]
fn the_longer_trained_base_loads_with_its_provenance_and_drives() {
    let ckpt =
        Path::new(env!("CARGO_MANIFEST_DIR")).join("checkpoints/navdp-tiny-long.safetensors");
    // 4500 steps of round 0, then 16 000 more from it (docs/RESULTS.md, sixth session).
    assert_eq!(checkpoint_meta(&ckpt)["pretrain_steps"], "16000");
    drives(&ckpt, "dingo");
}

/// `ckpt` runs one closed-loop episode per scene kind with each of `robots` (two samples per
/// decision: the same inference path as eight, in half the time).
fn drives(ckpt: &Path, robots: &str) {
    let o = xnavdp(&[
        "eval",
        "--checkpoint",
        ckpt.to_str().unwrap(),
        "--scenes",
        "1",
        "--episodes-per-scene",
        "1",
        "--candidates",
        "2",
        "--robots",
        robots,
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
}

#[test]
fn the_camera_mount_base_records_its_data_and_drives_every_robot() {
    let ckpt =
        Path::new(env!("CARGO_MANIFEST_DIR")).join("checkpoints/navdp-tiny-mounts.safetensors");
    // navdp-tiny-long trained 12 000 steps further on data seen from camera mounts drawn
    // across the three robots' (docs/RESULTS.md, seventh session).
    let meta = checkpoint_meta(&ckpt);
    assert_eq!(meta["pretrain_steps"], "12000");
    assert_eq!(
        meta["pretrain_init"],
        "checkpoints/navdp-tiny-long.safetensors"
    );
    let data: serde_json::Value =
        serde_json::from_str(meta["dataset_config"].as_str().unwrap()).unwrap();
    assert_eq!(data["camera_height_m"], serde_json::json!([0.35, 1.35]));
    drives(&ckpt, "dingo,go2,g1");
}

#[test]
fn the_one_run_base_records_its_recipe_and_drives_every_robot() {
    let ckpt =
        Path::new(env!("CARGO_MANIFEST_DIR")).join("checkpoints/navdp-tiny-onerun.safetensors");
    // One pretraining run from scratch on camera-mount data, 24 000 steps (docs/RESULTS.md,
    // eighth session).
    let meta = checkpoint_meta(&ckpt);
    assert_eq!(meta["pretrain_steps"], "24000");
    assert_eq!(meta["pretrain_init"], "");
    assert_eq!(meta["pretrain_samples"], "182402");
    let data: serde_json::Value =
        serde_json::from_str(meta["dataset_config"].as_str().unwrap()).unwrap();
    assert_eq!(data["episodes_per_scene"], 200);
    assert_eq!(data["nominal_mount_share"], 0.2);
    assert_eq!(data["camera_pitch_deg"], serde_json::json!([6.0, 12.0]));
    drives(&ckpt, "dingo,go2,g1");
}

#[test]
fn fit_score_refits_only_the_score_keeps_its_data_and_refuses_bad_configs() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let base = root.join("checkpoints/navdp-tiny.safetensors");
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("fit.safetensors");
    let fit = |extra: &[&str]| {
        let mut args = vec![
            "fit-score",
            "--checkpoint",
            base.to_str().unwrap(),
            "--out",
            out.to_str().unwrap(),
            "--seed",
            "3",
            "--set",
            "max_scenes=1",
            "--set",
            "collect.envs_per_scene=1",
            "--set",
            "collect.robots=[\"go2\"]",
            "--set",
            "collect.candidates=4",
            "--set",
            "collect.scored=4",
            "--set",
            "fit.steps=3",
            "--set",
            "fit.batch=4",
        ];
        args.extend_from_slice(extra);
        xnavdp(&args)
    };
    let o = fit(&[]);
    assert!(o.status.success(), "{}", stderr(&o));
    for line in [
        "collecting on 1 train scenes with 1 robots",
        "1/1 scenes (100 %)",
    ] {
        assert!(stderr(&o).contains(line), "{line}: {}", stderr(&o));
    }
    let data = xnavdp_policy::dataset::load(&dir.path().join("fit.data.safetensors")).unwrap();
    assert!(!data.is_empty());
    assert_eq!(data.scored_per_sample, 5);
    let csv = std::fs::read_to_string(dir.path().join("fit.loss.csv")).unwrap();
    assert_eq!(csv.lines().count(), 1 + 3);
    let meta = checkpoint_meta(&out);
    assert_eq!(meta["score_fit_states"], data.len().to_string());
    assert_eq!(meta["score_fit_base"], base.to_str().unwrap());
    assert!(
        meta["pretrain_config"].is_string(),
        "the base's provenance stays"
    );
    // Every tensor but the score's is the base's, bit for bit; the score moved.
    let load = |p: &Path| {
        let (_, tensors) = xnavdp_policy::checkpoint::load(p, &candle_core::Device::Cpu).unwrap();
        tensors
            .into_iter()
            .map(|(n, t)| (n, t.flatten_all().unwrap().to_vec1::<f32>().unwrap()))
            .collect::<std::collections::BTreeMap<_, _>>()
    };
    let (before, after) = (load(&base), load(&out));
    assert_eq!(
        before.keys().collect::<Vec<_>>(),
        after.keys().collect::<Vec<_>>()
    );
    let changed: Vec<&String> = before
        .iter()
        .filter(|(n, v)| after[*n] != **v)
        .map(|(n, _)| n)
        .collect();
    assert!(!changed.is_empty());
    assert!(
        changed.iter().all(|n| n.starts_with("score.")),
        "{changed:?}"
    );
    // A second call fits on the kept data.
    let o = fit(&["--set", "fit.steps=2"]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(stderr(&o).contains("fitting on"), "{}", stderr(&o));
    for bad in ["collect.scored=9", "fit.temperature=0.0", "beta=1.5"] {
        let o = fit(&["--set", bad]);
        assert!(!o.status.success(), "{bad}");
        assert!(stderr(&o).starts_with("error: "), "{bad}: {}", stderr(&o));
    }
}

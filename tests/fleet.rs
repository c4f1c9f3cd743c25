//! The actor–learner fleet as a user runs it: real processes, real iceoryx2 shared memory,
//! real files. Every test uses its own run (a fresh run id, so its own service names).

use std::path::{Path, PathBuf};
use std::process::{Command, Output, Stdio};
use std::time::{Duration, Instant};

fn exe() -> &'static str {
    env!("CARGO_BIN_EXE_xnavdp")
}

fn shipped() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("checkpoints/navdp-tiny.safetensors")
}

fn train(args: &[&str]) -> Output {
    Command::new(exe())
        .arg("train")
        .args(["--checkpoint", shipped().to_str().unwrap()])
        .args(args)
        .output()
        .expect("xnavdp runs")
}

/// `xnavdp train --resume DIR` with `args`, to completion.
fn resume(dir: &Path, args: &[&str]) -> Output {
    Command::new(exe())
        .args(["train", "--resume", dir.to_str().unwrap()])
        .args(args)
        .output()
        .expect("xnavdp runs")
}

/// Starts `xnavdp train` from the shipped checkpoint in the background.
fn spawn_train(args: &[&str]) -> std::process::Child {
    Command::new(exe())
        .arg("train")
        .args(["--checkpoint", shipped().to_str().unwrap()])
        .args(args)
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap()
}

/// Waits until the run in `dir` has logged `rounds` rounds.
fn wait_for_rounds(dir: &Path, rounds: usize) {
    let start = Instant::now();
    let metrics = dir.join("metrics.jsonl");
    while std::fs::read_to_string(&metrics).map_or(0, |t| t.lines().count()) < rounds {
        assert!(start.elapsed() < Duration::from_secs(120), "no rounds");
        std::thread::sleep(Duration::from_millis(50));
    }
}

fn stderr(o: &Output) -> String {
    String::from_utf8_lossy(&o.stderr).into_owned()
}

fn json(path: &Path) -> serde_json::Value {
    let text = std::fs::read_to_string(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    serde_json::from_str(&text).unwrap()
}

fn jsonl(path: &Path) -> Vec<serde_json::Value> {
    std::fs::read_to_string(path)
        .unwrap_or_else(|e| panic!("{}: {e}", path.display()))
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect()
}

/// Every transition an actor sent (in its incarnations after the first `skip` ones) was
/// received or counted as dropped, none was rejected, every actor adopted strictly
/// increasing weight versions, and each shard's dump holds what the learner held.
fn check_run(dir: &Path, actors: usize, skip: usize) -> serde_json::Value {
    let learner = json(&dir.join("learner.json"));
    assert_eq!(learner["rejected"], 0, "{learner}");
    let shards = learner["shards"].as_array().unwrap();
    assert_eq!(shards.len(), actors);
    for (i, shard) in shards.iter().enumerate() {
        let lives: Vec<_> = jsonl(&dir.join(format!("actors/actor-{i}.jsonl")))
            .into_iter()
            .skip(skip)
            .collect();
        let sent: u64 = lives.iter().map(|l| l["sent"].as_u64().unwrap()).sum();
        let got = shard["received"].as_u64().unwrap() + shard["dropped"].as_u64().unwrap();
        assert_eq!(got, sent, "actor {i}: {shard} vs {lives:?}");
        assert!(sent > 0);
        for life in &lives {
            let v: Vec<u64> = life["versions"]
                .as_array()
                .unwrap()
                .iter()
                .map(|v| v.as_u64().unwrap())
                .collect();
            assert!(!v.is_empty(), "actor {i} adopted no weights");
            assert!(v.windows(2).all(|w| w[0] < w[1]), "actor {i}: {v:?}");
        }
    }
    for (i, shard) in shards.iter().enumerate() {
        let dump = dir.join(format!("replay/shard-{i}.mcap"));
        let o = Command::new(exe())
            .args(["replay", "inspect", "--json", dump.to_str().unwrap()])
            .output()
            .unwrap();
        assert!(o.status.success(), "{}", stderr(&o));
        let r: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
        assert_eq!(r["transitions"], shard["held"], "{r}");
        assert_eq!(r["channels"]["/camera/depth"], shard["held"], "{r}");
        assert_eq!(r["channels"]["/map"], 1);
        assert!(
            r["metadata"]["xnavdp.run"]["config"]
                .as_str()
                .unwrap()
                .contains("preset")
        );
    }
    let metrics = jsonl(&dir.join("metrics.jsonl"));
    let rounds: Vec<u64> = metrics
        .iter()
        .map(|m| m["round"].as_u64().unwrap())
        .collect();
    assert!(rounds.windows(2).all(|w| w[1] == w[0] + 1), "{rounds:?}");
    assert!(dir.join("checkpoints/latest.safetensors").exists());
    learner
}

#[test]
fn two_runs_at_once_each_deliver_every_transition_and_advance_the_weights() {
    let tmp = tempfile::tempdir().unwrap();
    let (a, b) = (tmp.path().join("a"), tmp.path().join("b"));
    // Run b is asynchronous: its actors may run two rounds ahead of the weights, it trains
    // with DPMD-original and records planned chunks. Both start the actor updates after 4
    // critic updates.
    let spawn = |dir: &Path, seed: &str, lag: &str, method: &str, chunk: &str| {
        let out = dir.to_str().unwrap();
        spawn_train(&[
            "--out",
            out,
            "--updates",
            "12",
            "--seed",
            seed,
            "--max-policy-lag",
            lag,
            "--method",
            method,
            "--set",
            "learner.actor.critic_only_updates=4",
            "--set",
            chunk,
        ])
    };
    let (pa, pb) = (
        spawn(&a, "1", "0", "gqrm", "actor.record_chunk=executed"),
        spawn(&b, "2", "2", "dpmd", "actor.record_chunk=planned"),
    );
    for (p, dir) in [(pa, &a), (pb, &b)] {
        let o = p.wait_with_output().unwrap();
        assert!(o.status.success(), "{}", stderr(&o));
        let learner = check_run(dir, 2, 0);
        assert!(learner["updates"].as_u64().unwrap() >= 12, "{learner}");
        let m = jsonl(&dir.join("metrics.jsonl"));
        assert!(m.iter().any(|l| l["critic"]["loss"].as_f64().is_some()));
        // Actor updates after update 4, every second one: updates 6, 8, 10, 12, ...
        let actor_updates: u64 = m
            .iter()
            .filter_map(|l| l["actor"]["updates"].as_u64())
            .sum();
        assert!(actor_updates >= 4, "{actor_updates} actor updates");
        let first = m.iter().find(|l| l["actor"].is_object()).unwrap();
        assert!(first["updates"].as_u64().unwrap() > 4, "{first}");
        let temperature = first["actor"]["temperature"].as_f64().unwrap();
        assert!(temperature > 0.0 && temperature != 1.0, "{first}");
        let (all, kept) = (
            first["actor"]["length_all"].as_f64().unwrap(),
            first["actor"]["length_kept"].as_f64().unwrap(),
        );
        assert!(all > 0.1 && all < 13.0 && kept >= 0.0, "{first}");
        for plot in [
            "critic_loss",
            "actor_loss",
            "temperature",
            "success",
            "q",
            "behind",
            "length",
        ] {
            assert!(dir.join(format!("plots/{plot}.png")).exists(), "{plot}");
        }
    }
    let lag = |dir: &Path| {
        let text = std::fs::read_to_string(dir.join("config.toml")).unwrap();
        text.lines().any(|l| l.trim() == "max_policy_lag = 2")
    };
    assert!(!lag(&a) && lag(&b));
    let (ra, rb) = (json(&a.join("run.json")), json(&b.join("run.json")));
    assert_ne!(ra["run_id"], rb["run_id"]);
}

/// The pid in `dir/actors/actor-I.pid`, once it differs from `not`.
fn actor_pid(dir: &Path, i: usize, not: Option<i32>) -> i32 {
    let start = Instant::now();
    loop {
        let pid = std::fs::read_to_string(dir.join(format!("actors/actor-{i}.pid")))
            .ok()
            .and_then(|t| t.trim().parse().ok());
        if let Some(pid) = pid.filter(|&p| Some(p) != not) {
            return pid;
        }
        assert!(
            start.elapsed() < Duration::from_secs(60),
            "actor {i} not restarted"
        );
        std::thread::sleep(Duration::from_millis(50));
    }
}

fn kill9(pid: i32) {
    let killed = Command::new("kill")
        .args(["-9", &pid.to_string()])
        .status()
        .unwrap();
    assert!(killed.success());
}

#[test]
fn a_killed_actor_is_restarted_and_the_run_finishes() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("crash");
    let child = spawn_train(&["--out", dir.to_str().unwrap(), "--updates", "40"]);
    // Wait until the run has done a round, then SIGKILL actor 0, twice.
    wait_for_rounds(&dir, 2);
    let first = actor_pid(&dir, 0, None);
    kill9(first);
    let rounds = std::fs::read_to_string(dir.join("metrics.jsonl"))
        .unwrap()
        .lines()
        .count();
    wait_for_rounds(&dir, rounds + 2);
    kill9(actor_pid(&dir, 0, Some(first)));
    let o = child.wait_with_output().unwrap();
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(stderr(&o).contains("actor 0 died"), "{}", stderr(&o));
    let log = std::fs::read_to_string(dir.join("logs/actor-0.log")).unwrap();
    assert!(log.contains("incarnation 2"), "{log}");
    let learner = json(&dir.join("learner.json"));
    assert!(learner["updates"].as_u64().unwrap() >= 40, "{learner}");
    // The killed incarnations wrote no summary; the last one finished cleanly.
    let lives = jsonl(&dir.join("actors/actor-0.jsonl"));
    assert_eq!(lives.len(), 1);
    assert_eq!(lives[0]["stop"], "shutdown");
    // A restart is not a loss: a new incarnation numbers its records from a new range, and
    // only what a killed one sent and never delivered counts as dropped.
    let dropped = learner["shards"][0]["dropped"].as_u64().unwrap();
    assert!(dropped < 1000, "{learner}");
    // The fleet's counters carry the killed incarnations' steps instead of starting over.
    let steps: Vec<u64> = jsonl(&dir.join("metrics.jsonl"))
        .iter()
        .map(|m| m["env_steps"].as_u64().unwrap())
        .collect();
    assert!(steps.windows(2).all(|w| w[0] <= w[1]), "{steps:?}");
}

#[test]
fn actors_that_give_up_on_a_stalled_learner_are_restarted_and_the_run_finishes() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("stall");
    let dir_s = dir.to_str().unwrap().to_string();
    let child = spawn_train(&[
        "--out",
        &dir_s,
        "--updates",
        "80",
        "--set",
        "actor.weight_timeout_s=3.0",
        // A loaded machine makes rounds slower than that short patience: restarts may
        // repeat until the learner catches up, and must not end the run.
        "--set",
        "max_restarts=1000",
    ]);
    wait_for_rounds(&dir, 2);
    // Freeze the learner past the actors' patience, as a starved learner on a loaded
    // machine is: both actors stop waiting, exit as failures and come back.
    let learner = processes_mentioning(&format!("learner\0--run-dir\0{dir_s}"));
    assert_eq!(learner.len(), 1, "{learner:?}");
    let signal = |sig: &str| {
        let sent = Command::new("kill")
            .args([sig, &learner[0].to_string()])
            .status()
            .unwrap();
        assert!(sent.success());
    };
    signal("-STOP");
    let start = Instant::now();
    let lives = dir.join("actors/actor-0.jsonl");
    while std::fs::read_to_string(&lives).map_or(0, |t| t.lines().count()) == 0 {
        assert!(
            start.elapsed() < Duration::from_secs(60),
            "actor 0 kept waiting"
        );
        std::thread::sleep(Duration::from_millis(100));
    }
    signal("-CONT");
    let o = child.wait_with_output().unwrap();
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(stderr(&o).contains("actor 0 died"), "{}", stderr(&o));
    let lives = jsonl(&lives);
    assert_eq!(
        lives.first().unwrap()["stop"],
        "learner-timeout",
        "{lives:?}"
    );
    assert_eq!(lives.last().unwrap()["stop"], "shutdown", "{lives:?}");
    let learner = json(&dir.join("learner.json"));
    assert!(learner["updates"].as_u64().unwrap() >= 80, "{learner}");
}

/// Pids of running processes whose command line mentions `needle`.
fn processes_mentioning(needle: &str) -> Vec<u32> {
    let mut found = Vec::new();
    for entry in std::fs::read_dir("/proc").unwrap().flatten() {
        let Ok(pid) = entry.file_name().to_string_lossy().parse::<u32>() else {
            continue;
        };
        let cmdline = std::fs::read(entry.path().join("cmdline")).unwrap_or_default();
        let status = std::fs::read_to_string(entry.path().join("status")).unwrap_or_default();
        let zombie = status
            .lines()
            .any(|l| l.starts_with("State:") && l.contains('Z'));
        if !zombie && String::from_utf8_lossy(&cmdline).contains(needle) {
            found.push(pid);
        }
    }
    found
}

#[test]
fn a_second_launcher_is_refused_and_a_killed_launcher_takes_its_fleet_with_it() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("locked");
    let dir_s = dir.to_str().unwrap().to_string();
    let mut child = spawn_train(&["--out", &dir_s, "--updates", "400"]);
    wait_for_rounds(&dir, 2);
    let o = resume(&dir, &["--updates", "500"]);
    assert_eq!(o.status.code(), Some(1));
    let launcher = child.id().to_string();
    assert!(
        stderr(&o).contains("in use by another launcher"),
        "{}",
        stderr(&o)
    );
    assert!(stderr(&o).contains(&launcher), "{}", stderr(&o));
    assert!(
        processes_mentioning(&dir_s).len() >= 3,
        "learner and actors run"
    );
    kill9(child.id() as i32);
    child.wait().unwrap();
    let start = Instant::now();
    while !processes_mentioning(&dir_s).is_empty() {
        assert!(
            start.elapsed() < Duration::from_secs(10),
            "orphans: {:?}",
            processes_mentioning(&dir_s)
        );
        std::thread::sleep(Duration::from_millis(100));
    }
}

#[test]
fn a_resumed_run_continues_its_counters_and_bad_input_is_refused() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("resume");
    let o = train(&["--out", dir.to_str().unwrap(), "--updates", "24"]);
    assert!(o.status.success(), "{}", stderr(&o));
    let first = check_run(&dir, 2, 0);
    let rounds = first["rounds"].as_u64().unwrap();
    let o = Command::new(exe())
        .args([
            "replay",
            "cat",
            "--limit",
            "3",
            dir.join("replay/shard-1.mcap").to_str().unwrap(),
        ])
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", stderr(&o));
    let lines: Vec<serde_json::Value> = String::from_utf8_lossy(&o.stdout)
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    assert_eq!(lines.len(), 3);
    assert!(lines.iter().all(|l| l["actor"] == 1));
    let o = train(&["--out", dir.to_str().unwrap()]);
    assert_eq!(o.status.code(), Some(1));
    assert!(stderr(&o).contains("--resume"), "{}", stderr(&o));

    let o = resume(&dir, &["--updates", "40"]);
    assert!(o.status.success(), "{}", stderr(&o));
    let second = check_run(&dir, 2, 1);
    assert!(second["updates"].as_u64().unwrap() >= 40, "{second}");
    for (a, b) in first["shards"]
        .as_array()
        .unwrap()
        .iter()
        .zip(second["shards"].as_array().unwrap())
    {
        assert_eq!(
            b["refilled"], a["held"],
            "the resumed learner refills its shards from the dumps"
        );
    }
    assert!(second["rounds"].as_u64().unwrap() > rounds);
    // Both actors of the resumed run keep to the learner's rounds (the quick preset's 4 steps,
    // no lag) and lose nothing: issue 17 saw one run 245–265 steps against ~41 for the
    // other, with most of its records dropped, when it missed the first broadcast.
    let steps: Vec<u64> = (0..2)
        .map(|i| {
            let lives = jsonl(&dir.join(format!("actors/actor-{i}.jsonl")));
            lives.last().unwrap()["steps"].as_u64().unwrap()
        })
        .collect();
    assert!(
        steps[0].abs_diff(steps[1]) <= 8,
        "steps per actor {steps:?}"
    );
    let resumed_rounds = second["rounds"].as_u64().unwrap() - rounds;
    assert!(
        steps.iter().all(|&s| s <= 4 * (resumed_rounds + 1)),
        "steps per actor {steps:?} in {resumed_rounds} rounds of 4 steps"
    );
    for shard in second["shards"].as_array().unwrap() {
        assert_eq!(shard["dropped"], 0, "{shard}");
    }
    let metrics = jsonl(&dir.join("metrics.jsonl"));
    let numbers: Vec<u64> = metrics
        .iter()
        .map(|m| m["round"].as_u64().unwrap())
        .collect();
    assert!(numbers.windows(2).all(|w| w[1] == w[0] + 1), "{numbers:?}");

    let log = std::fs::read_to_string(dir.join("logs/learner.log")).unwrap();
    // One log per process, through `tracing` with levels.
    assert!(
        log.lines()
            .any(|l| l.contains(" INFO ") && l.contains("resumed from")),
        "{log}"
    );
    // A dump cut short: the resumed run keeps its whole records, says so on the launcher's
    // stderr and goes on (issue 17: the learner failed and only its log said why).
    let dump = dir.join("replay/shard-1.mcap");
    let bytes = std::fs::read(&dump).unwrap();
    std::fs::write(&dump, &bytes[..bytes.len() / 2]).unwrap();
    let o = resume(&dir, &["--updates", "48"]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(
        stderr(&o).contains(" WARN ") && stderr(&o).contains("shard-1.mcap is damaged"),
        "{}",
        stderr(&o)
    );
    let third = json(&dir.join("learner.json"));
    let refilled = third["shards"][1]["refilled"].as_u64().unwrap();
    let held = second["shards"][1]["held"].as_u64().unwrap();
    assert!(refilled < held, "refilled {refilled} of {held}");
    assert_eq!(third["shards"][0]["refilled"], second["shards"][0]["held"]);
    // An edited config is checked as a new one is, before any process starts.
    let config = std::fs::read_to_string(dir.join("config.toml")).unwrap();
    let edited = config.replace("stale_actor_s = 10.0", "stale_actor_s = -1.0");
    assert_ne!(edited, config, "the config names stale_actor_s");
    std::fs::write(dir.join("config.toml"), edited).unwrap();
    let o = resume(&dir, &[]);
    assert_eq!(o.status.code(), Some(1));
    assert!(stderr(&o).contains("stale_actor_s"), "{}", stderr(&o));
    std::fs::write(dir.join("config.toml"), "actors = \"many\"").unwrap();
    let o = resume(&dir, &[]);
    assert_eq!(o.status.code(), Some(1));
    assert!(
        stderr(&o).contains("not a valid run config"),
        "{}",
        stderr(&o)
    );
    let garbage = tmp.path().join("garbage.safetensors");
    std::fs::write(&garbage, b"not a checkpoint").unwrap();
    let never = tmp.path().join("never");
    let o = Command::new(exe())
        .args(["train", "--out", never.to_str().unwrap()])
        .args(["--checkpoint", garbage.to_str().unwrap()])
        .output()
        .unwrap();
    assert_eq!(o.status.code(), Some(1));
    assert!(stderr(&o).contains("cannot use"), "{}", stderr(&o));
    assert!(!never.exists(), "nothing is started for a bad checkpoint");
    let o = train(&[
        "--out",
        tmp.path().join("x").to_str().unwrap(),
        "--preset",
        "huge",
    ]);
    assert!(stderr(&o).contains("unknown preset"), "{}", stderr(&o));
    for (bad, says) in [
        (["--method", "ppo"], "--method: unknown `ppo`"),
        (["--explore", "wild"], "--explore: unknown `wild`"),
        (["--set", "learner.actor.top_k=0"], "top_k"),
        (["--set", "learner.stale_actor_s=-1"], "stale_actor_s"),
        (["--set", "actor.env.envs=0"], "actor.env.envs"),
        (["--set", "actor.greedy_prob=2"], "greedy_prob"),
        (["--set", "learner.critic.minibatch=0"], "critic.minibatch"),
        (["--set", "learner.actor.tpo_k=3"], "valid config"),
    ] {
        let out = tmp.path().join("bad-flag");
        let mut args = vec!["--out", out.to_str().unwrap()];
        args.extend(bad);
        let o = train(&args);
        assert_eq!(o.status.code(), Some(1), "{bad:?}");
        assert!(stderr(&o).contains(says), "{bad:?}: {}", stderr(&o));
        assert!(!out.exists(), "{bad:?} created a run folder");
    }
}

#[test]
fn malformed_records_are_rejected_and_counted_and_the_learner_carries_on() {
    use iceoryx2::prelude::*;
    use xnavdp_shm_protocol::{
        DEPTH_PIXELS, Heartbeat, RecordHeader, RewardTerms, ServiceLimits, ServiceNames,
        Transition, services,
    };
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("rogue");
    // A finished run gives the folder (config, run id, checkpoint); its learner is restarted
    // alone and fed by hand.
    let o = train(&[
        "--out",
        dir.to_str().unwrap(),
        "--updates",
        "4",
        "--actors",
        "1",
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let run_id = json(&dir.join("run.json"))["run_id"].as_u64().unwrap();
    let mut learner = Command::new(exe())
        .args(["learner", "--run-dir", dir.to_str().unwrap()])
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();

    set_log_level(LogLevel::Error);
    let node = NodeBuilder::new().create::<ipc::Service>().unwrap();
    let names = ServiceNames::new(run_id);
    let limits = ServiceLimits::for_fleet(1, 2, 4);
    let transitions = services::transitions(&node, &names, &limits).unwrap();
    let publisher = transitions.publisher_builder().create().unwrap();
    let beats = services::heartbeat(&node, &names, &limits)
        .unwrap()
        .publisher_builder()
        .create()
        .unwrap();
    let good = |seq: u64| {
        let mut header = RecordHeader::new(run_id, 0);
        header.sequence = seq;
        Transition {
            header,
            goal: [1.0, 0.5],
            pose: [0.0; 3],
            depth: [2.0; DEPTH_PIXELS],
            chunk: [[0.1, 0.0]; 24],
            reward: -0.5,
            terms: RewardTerms::default(),
            steps: 30,
            cost_to_go: [0.0; xnavdp_shm_protocol::COST_PATCH_CELLS],
        }
    };
    // Wait for the learner's subscriber before sending.
    let start = Instant::now();
    while transitions.dynamic_config().number_of_subscribers() == 0 {
        assert!(
            start.elapsed() < Duration::from_secs(60),
            "the learner never subscribed"
        );
        std::thread::sleep(Duration::from_millis(20));
    }
    let spoiled: Vec<fn(&mut Transition)> = vec![
        |t| t.header.magic = 0xdead_beef,
        |t| t.header.version = 99,
        |t| t.depth[7] = f32::NAN,
        |t| t.header.run_id ^= 1,
        |t| t.header.env_id = 9,
    ];
    let mut seq = 0;
    for spoil in &spoiled {
        let mut t = good(seq);
        spoil(&mut t);
        publisher.send_copy(t).unwrap();
    }
    for _ in 0..3 {
        publisher.send_copy(good(seq)).unwrap();
        seq += 1;
    }
    let mut header = RecordHeader::new(run_id, 0);
    header.sequence = seq;
    let last = Heartbeat {
        header,
        env_steps: 0,
        episodes: 0,
        successes: 0,
        eval_episodes: 0,
        eval_successes: 0,
        last: 1,
        _pad: 0,
    };
    std::thread::sleep(Duration::from_millis(300));
    beats.send_copy(last).unwrap();
    std::thread::sleep(Duration::from_millis(300));
    assert!(
        learner.try_wait().unwrap().is_none(),
        "the learner must survive bad records"
    );
    let term = Command::new("kill")
        .args(["-TERM", &learner.id().to_string()])
        .status()
        .unwrap();
    assert!(term.success());
    let status = learner.wait().unwrap();
    assert!(status.success(), "learner exit {status}");
    let summary = json(&dir.join("learner.json"));
    assert_eq!(summary["rejected"], 5, "{summary}");
    assert_eq!(summary["shards"][0]["received"], 3, "{summary}");
    assert_eq!(summary["shards"][0]["dropped"], 0, "{summary}");
    assert_eq!(summary["stop"], "signal");
}

#[test]
fn a_killed_learner_stops_the_run_and_resume_continues_from_its_last_checkpoint() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("learner-crash");
    let child = spawn_train(&["--out", dir.to_str().unwrap(), "--updates", "400"]);
    wait_for_rounds(&dir, 3);
    let metrics = dir.join("metrics.jsonl");
    // The learner is the launcher's first child: find it by its command line.
    let pid = std::fs::read_dir("/proc")
        .unwrap()
        .filter_map(|e| e.ok())
        .find_map(|e| {
            let cmd = std::fs::read(e.path().join("cmdline")).ok()?;
            let cmd = String::from_utf8_lossy(&cmd).replace('\0', " ");
            (cmd.contains(" learner ") && cmd.contains(dir.to_str().unwrap()))
                .then(|| e.file_name().to_string_lossy().into_owned())
        })
        .expect("the learner process");
    assert!(
        Command::new("kill")
            .args(["-9", &pid])
            .status()
            .unwrap()
            .success()
    );
    let o = child.wait_with_output().unwrap();
    assert_eq!(o.status.code(), Some(1), "{}", stderr(&o));
    assert!(stderr(&o).contains("--resume"), "{}", stderr(&o));
    let before = jsonl(&metrics).last().unwrap()["round"].as_u64().unwrap();

    let o = resume(&dir, &["--updates", "24"]);
    assert!(o.status.success(), "{}", stderr(&o));
    let after = json(&dir.join("learner.json"));
    assert!(after["rounds"].as_u64().unwrap() > before, "{after}");
    assert!(after["updates"].as_u64().unwrap() >= 24, "{after}");
    let rounds: Vec<u64> = jsonl(&metrics)
        .iter()
        .map(|m| m["round"].as_u64().unwrap())
        .collect();
    // Rounds after the last checkpoint may repeat; they never go backwards past it.
    assert!(rounds.last().unwrap() > &before, "{rounds:?}");
}

/// A TCP port nothing listens on now.
fn free_port() -> u16 {
    let listener = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
    listener.local_addr().unwrap().port()
}

/// The two "hosts" of the tests. iceoryx2 keeps a small file per namespace in /dev/shm, so
/// the names are fixed (runs never meet anyway: their services carry the run id).
const LEARNER_HOST: &str = "xnavdp_test_learner_host_";
const ACTOR_HOST: &str = "xnavdp_test_actor_host_";

/// `xnavdp` with this "host"'s own iceoryx2 namespace: processes of two namespaces share no
/// memory, as on two machines.
fn on_host(namespace: &str) -> Command {
    let mut c = Command::new(exe());
    c.env("XNAVDP_IPC_NAMESPACE", namespace);
    c
}

/// A learner host with one local actor and a second "host" with one actor, over loopback
/// TCP, each with its own iceoryx2 namespace: the learner host's `train` and a function that
/// starts the second host's `actors` (the same name and folder each time).
fn two_hosts(
    tmp: &Path,
    updates: &str,
) -> (
    PathBuf,
    PathBuf,
    std::process::Child,
    impl Fn() -> std::process::Child,
) {
    let (dir, remote) = (tmp.join("learner-host"), tmp.join("actor-host"));
    let port = free_port();
    let endpoint = format!("tcp/127.0.0.1:{port}");
    let learner_host = on_host(LEARNER_HOST)
        .arg("train")
        .args(["--checkpoint", shipped().to_str().unwrap()])
        .args([
            "--out",
            dir.to_str().unwrap(),
            "--updates",
            updates,
            "--actors",
            "1",
        ])
        .args(["--listen", &endpoint, "--remote-actors", "1"])
        // A host that is gone holds the rounds up for 3 s, not the default 10.
        .args(["--set", "learner.stale_actor_s=3"])
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let remote_dir = remote.clone();
    let actor_host = move || {
        on_host(ACTOR_HOST)
            .args([
                "actors",
                "--connect",
                &endpoint,
                "--count",
                "1",
                "--host",
                "second",
            ])
            .args(["--out", remote_dir.to_str().unwrap()])
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .unwrap()
    };
    (dir, remote, learner_host, actor_host)
}

fn rounds_so_far(dir: &Path) -> usize {
    std::fs::read_to_string(dir.join("metrics.jsonl")).map_or(0, |t| t.lines().count())
}

#[test]
fn actors_on_a_second_host_join_over_zenoh_and_survive_a_restart_of_their_gateway() {
    let tmp = tempfile::tempdir().unwrap();
    let (dir, remote, learner_host, actor_host) = two_hosts(tmp.path(), "64");
    let host = actor_host();
    // Rounds wait for the remote actor as for a local one; then its gateway is killed.
    wait_for_rounds(&dir, 3);
    let gateway: i32 = std::fs::read_to_string(remote.join("gateway.pid"))
        .unwrap()
        .trim()
        .parse()
        .unwrap();
    kill9(gateway);
    let o = learner_host.wait_with_output().unwrap();
    assert!(o.status.success(), "{}", stderr(&o));
    let a = host.wait_with_output().unwrap();
    assert!(a.status.success(), "{}", stderr(&a));
    assert!(stderr(&a).contains("the gateway died"), "{}", stderr(&a));

    let learner = json(&dir.join("learner.json"));
    assert_eq!(learner["rejected"], 0, "{learner}");
    assert!(learner["updates"].as_u64().unwrap() >= 64, "{learner}");
    // Every record the remote actor sent arrived or is counted as lost in flight; the
    // learner's shutdown reached it through both gateways.
    let lives = jsonl(&remote.join("actors/actor-1.jsonl"));
    assert_eq!(lives.len(), 1, "{lives:?}");
    assert_eq!(lives[0]["stop"], "shutdown");
    let sent = lives[0]["sent"].as_u64().unwrap();
    let shard = &learner["shards"][1];
    let got = shard["received"].as_u64().unwrap();
    assert!(
        got > 0 && got + shard["dropped"].as_u64().unwrap() == sent,
        "{shard} vs {sent}"
    );
    assert!(shard["dropped"].as_u64().unwrap() < sent / 2, "{shard}");
    let versions = lives[0]["versions"].as_array().unwrap();
    assert!(versions.len() > 3, "the remote actor adopted {versions:?}");
    // The killed gateway life wrote nothing, the restarted one its counters.
    let gateways = jsonl(&remote.join("gateway.jsonl"));
    assert_eq!(gateways.len(), 1);
    assert!(gateways[0]["sent"]["transitions"].as_u64().unwrap() > 0);
    assert_eq!(gateways[0]["rejected"], 0);
    assert!(
        !dir.join("actors/actor-1.pid").exists(),
        "no local process ran actor 1"
    );
}

#[test]
fn a_second_host_that_goes_and_comes_back_gets_its_actor_ids_again() {
    let tmp = tempfile::tempdir().unwrap();
    let (dir, remote, learner_host, actor_host) = two_hosts(tmp.path(), "96");
    let first = actor_host();
    wait_for_rounds(&dir, 3);
    // The whole host goes (its launcher killed, which takes its children with it) and
    // comes back under the same name.
    kill9(first.id() as i32);
    let _ = first.wait_with_output().unwrap();
    wait_for_rounds(&dir, rounds_so_far(&dir) + 2);
    let second = actor_host();
    let o = learner_host.wait_with_output().unwrap();
    assert!(o.status.success(), "{}", stderr(&o));
    let a = second.wait_with_output().unwrap();
    assert!(a.status.success(), "{}", stderr(&a));
    assert!(stderr(&a).contains("actors 1..2"), "{}", stderr(&a));

    let learner = json(&dir.join("learner.json"));
    assert_eq!(learner["rejected"], 0, "{learner}");
    assert!(learner["updates"].as_u64().unwrap() >= 96, "{learner}");
    // Two lives of actor 1, the second a new incarnation that the learner's shutdown
    // stopped. What the first had in flight when its host died may be lost without a count
    // (docs/ARCHITECTURE.md, "Many machines").
    let lives = jsonl(&remote.join("actors/actor-1.jsonl"));
    assert_eq!(lives.len(), 2, "{lives:?}");
    assert_eq!(lives[1]["stop"], "shutdown");
    let log = std::fs::read_to_string(remote.join("logs/actor-1.log")).unwrap();
    assert!(log.contains("incarnation 11"), "{log}");
    // Never twice (the new launch waits for the old gateway), and what is lost is at most
    // about one round's records.
    let sent: u64 = lives.iter().map(|l| l["sent"].as_u64().unwrap()).sum();
    let shard = &learner["shards"][1];
    let accounted = shard["received"].as_u64().unwrap() + shard["dropped"].as_u64().unwrap();
    assert!(
        accounted <= sent && sent - accounted <= 8,
        "{shard} vs {sent}"
    );
    assert!(
        lives
            .iter()
            .all(|l| !l["versions"].as_array().unwrap().is_empty())
    );
}

#[test]
fn a_host_that_cannot_join_is_told_why_and_writes_nothing() {
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("host");
    let port = free_port();
    let nobody = format!("tcp/127.0.0.1:{port}");
    let actors = |connect: &str, extra: &[&str]| {
        Command::new(exe())
            .args([
                "actors",
                "--connect",
                connect,
                "--out",
                out.to_str().unwrap(),
            ])
            .args(["--join-timeout", "2"])
            .args(extra)
            .output()
            .unwrap()
    };
    for (connect, extra, says) in [
        (nobody.as_str(), &[][..], "no learner answered"),
        ("not-an-endpoint", &[][..], "is not a Zenoh endpoint"),
        (
            nobody.as_str(),
            &["--count", "0"][..],
            "--count must be at least 1",
        ),
    ] {
        let o = actors(connect, extra);
        assert!(!o.status.success());
        assert!(stderr(&o).contains(says), "{connect}: {}", stderr(&o));
        assert!(!out.exists(), "a failed join wrote {}", out.display());
    }
    let dir = tmp.path().join("run");
    for (args, says) in [
        (&["--remote-actors", "1"][..], "--listen"),
        (
            &["--listen", &nobody, "--remote-actors", "0"][..],
            "--remote-actors",
        ),
    ] {
        let o = train(&[&["--out", dir.to_str().unwrap()][..], args].concat());
        assert!(!o.status.success());
        assert!(stderr(&o).contains(says), "{args:?}: {}", stderr(&o));
        assert!(!dir.join("config.toml").exists());
    }
}

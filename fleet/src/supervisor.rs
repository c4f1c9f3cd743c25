//! The launcher: starts the learner and the actors as child processes of one executable,
//! restarts an actor that dies, shows one status line per round, and stops the fleet on
//! Ctrl-C or when the learner ends.
//!
//! The executable must accept `learner --run-dir DIR [--resume]` and `actor --run-dir DIR
//! --actor-id I --incarnation K` and run [`crate::process::learner`] / [`crate::process::actor`]
//! (the `xnavdp` binary does).

use std::io::{BufRead, IsTerminal, Seek, SeekFrom};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use iceoryx2::prelude::*;
use iceoryx2::service::ipc::Service as Ipc;

use xnavdp_learner::critic_update::TdStats;
use xnavdp_learner::gqrm::ActorStats;
use xnavdp_learner::process::RoundMetrics;
use xnavdp_shm_protocol::services;

use xnavdp_scenes::files::FileError;

use crate::error::FleetError;
use crate::folder::RunFolder;

/// A run the launcher saw to its end.
pub struct Finished {
    pub seconds: f64,
}

/// Runs `run`'s fleet from `exe` until the learner ends; an actor that dies is restarted
/// up to the config's `max_restarts`.
pub fn supervise(run: &RunFolder, exe: &Path) -> Result<Finished, FleetError> {
    let config = &run.config;
    let dir = &run.dir;
    let dir_s = dir.to_string_lossy().into_owned();
    let node = services::node("xnavdp-train")?;
    clean_stale(&node);
    let logs = dir.join("logs");
    std::fs::create_dir_all(&logs).map_err(FileError::on("create", &logs))?;
    tracing::info!(
        "run {:016x} in {}: {} actors x {} envs, preset {}, {}",
        run.run_id,
        dir.display(),
        config.actors,
        config.actor.env.envs,
        config.preset,
        if run.resumed { "resumed" } else { "new" }
    );

    let mut learner_args = vec!["learner".to_string(), "--run-dir".into(), dir_s.clone()];
    if run.resumed {
        learner_args.push("--resume".into());
    }
    let learner_log = logs.join("learner.log");
    let mut log_offset = std::fs::metadata(&learner_log).map_or(0, |m| m.len());
    let mut learner = spawn(exe, learner_args, learner_log, config.learner.threads)?;
    let mut actors: Vec<Restarting> = (0..config.local_actors())
        .map(|i| Restarting::actor(exe, dir, i, 0, config.actor.threads))
        .collect::<Result<_, _>>()?;
    let mut gateway = match &config.remote {
        Some(_) => Some(Restarting::gateway(exe, dir, None)?),
        None => None,
    };

    let tty = std::io::stderr().is_terminal();
    let metrics = run.metrics();
    let mut offset = std::fs::metadata(&metrics).map_or(0, |m| m.len());
    let started = Instant::now();
    let mut interrupted = false;
    let learner_status = loop {
        if services::stop_requested(&node, Duration::from_millis(200)) && !interrupted {
            interrupted = true;
            leave_status_line(tty);
            tracing::info!("stopping: asking the learner and actors to finish…");
            terminate(&learner.child);
            actors.iter().for_each(Restarting::stop);
        }
        if let Some(status) = learner.try_wait()? {
            break status;
        }
        let restarts = |what: &str, n: u32, status: std::process::ExitStatus| {
            clean_stale(&node);
            leave_status_line(tty);
            tracing::warn!("{what} died ({status}); restarting it (restart {n})");
        };
        for (i, a) in actors.iter_mut().enumerate() {
            if let Some((status, times)) =
                a.poll(exe, config.max_restarts, interrupted, |n, st| {
                    restarts(&format!("actor {i}"), n, st)
                })?
            {
                terminate(&learner.child);
                return Err(FleetError::ActorDied {
                    actor: i,
                    times,
                    status,
                    log: a.log.clone(),
                });
            }
        }
        if let Some(g) = gateway.as_mut()
            && let Some((status, times)) =
                g.poll(exe, config.max_restarts, interrupted, |n, st| {
                    restarts("the gateway", n, st)
                })?
        {
            terminate(&learner.child);
            return Err(FleetError::GatewayDied {
                times,
                status,
                log: g.log.clone(),
            });
        }
        forward_warnings(&learner.log, &mut log_offset, tty);
        if let Some(m) = newest_metrics(&metrics, &mut offset) {
            let line = status_line(&m);
            if tty {
                eprint!("\r{line}\x1b[K");
            } else {
                eprintln!("{line}");
            }
        }
    };
    forward_warnings(&learner.log, &mut log_offset, tty);
    // A learner that finished sent the actors their shutdown; one that died did not.
    if !learner_status.success() {
        actors.iter().for_each(Restarting::stop);
    }
    let deadline = Instant::now() + Duration::from_secs(20);
    for a in &mut actors {
        a.wait_until(deadline)?;
    }
    // Stopped last: it carries the learner's shutdown to the remote actors before it exits.
    if let Some(g) = &mut gateway {
        g.stop();
        g.wait_until(Instant::now() + Duration::from_secs(5))?;
    }
    clean_stale(&node);
    if tty {
        eprintln!();
    }
    if !learner_status.success() {
        return Err(FleetError::LearnerFailed {
            status: learner_status,
            log: learner.log,
            dir: dir.clone(),
        });
    }
    Ok(Finished {
        seconds: started.elapsed().as_secs_f64(),
    })
}

/// One child process the launcher owns.
struct Proc {
    child: Child,
    log: PathBuf,
}

impl Proc {
    fn try_wait(&mut self) -> Result<Option<std::process::ExitStatus>, FleetError> {
        self.child.try_wait().map_err(FleetError::Wait)
    }
}

/// A child the launcher restarts when it dies (an actor, a gateway): each start is a new
/// incarnation, and after `max_restarts` restarts the launcher gives up.
pub(crate) struct Restarting {
    args: Vec<String>,
    /// Actors number their records by incarnation; `None` for a child without one.
    incarnation: Option<u64>,
    restarts: u32,
    threads: usize,
    pub(crate) log: PathBuf,
    proc: Option<Proc>,
}

impl Restarting {
    /// Actor `id` of the run in `dir`, from `incarnation` on.
    pub(crate) fn actor(
        exe: &Path,
        dir: &Path,
        id: u32,
        incarnation: u64,
        threads: usize,
    ) -> Result<Restarting, FleetError> {
        let args = [
            "actor",
            "--run-dir",
            &dir.to_string_lossy(),
            "--actor-id",
            &id.to_string(),
        ];
        let log = dir.join("logs").join(format!("actor-{id}.log"));
        Restarting::start(
            exe,
            args.map(String::from).to_vec(),
            Some(incarnation),
            threads,
            log,
        )
    }

    /// The run's gateway on this host (`connect`: an actor host's).
    pub(crate) fn gateway(
        exe: &Path,
        dir: &Path,
        connect: Option<&str>,
    ) -> Result<Restarting, FleetError> {
        let mut args: Vec<String> = ["gateway", "--run-dir", &dir.to_string_lossy()]
            .map(String::from)
            .to_vec();
        if let Some(e) = connect {
            args.extend(["--connect".to_string(), e.to_string()]);
        }
        Restarting::start(exe, args, None, 1, dir.join("logs/gateway.log"))
    }

    fn start(
        exe: &Path,
        args: Vec<String>,
        incarnation: Option<u64>,
        threads: usize,
        log: PathBuf,
    ) -> Result<Restarting, FleetError> {
        let mut r = Restarting {
            args,
            incarnation,
            restarts: 0,
            threads,
            log,
            proc: None,
        };
        r.proc = Some(spawn(exe, r.command(), r.log.clone(), threads)?);
        Ok(r)
    }

    fn command(&self) -> Vec<String> {
        let mut args = self.args.clone();
        if let Some(k) = self.incarnation {
            args.extend(["--incarnation".to_string(), k.to_string()]);
        }
        args
    }

    /// Whether it has exited for good (finished, or stopped after an interrupt).
    pub(crate) fn done(&self) -> bool {
        self.proc.is_none()
    }

    /// Reaps it if it exited: a clean exit (or any exit after an interrupt) is the end; a
    /// failure starts the next incarnation, `on_restart(n, status)` told first. The exit status and
    /// the restarts when it died once too often.
    pub(crate) fn poll(
        &mut self,
        exe: &Path,
        max_restarts: u32,
        interrupted: bool,
        on_restart: impl FnOnce(u32, std::process::ExitStatus),
    ) -> Result<Option<(std::process::ExitStatus, u32)>, FleetError> {
        let Some(p) = self.proc.as_mut() else {
            return Ok(None);
        };
        let Some(status) = p.try_wait()? else {
            return Ok(None);
        };
        self.proc = None;
        if interrupted || status.success() {
            return Ok(None);
        }
        self.restarts += 1;
        if self.restarts > max_restarts {
            return Ok(Some((status, self.restarts)));
        }
        self.incarnation = self.incarnation.map(|k| k + 1);
        on_restart(self.restarts, status);
        self.proc = Some(spawn(exe, self.command(), self.log.clone(), self.threads)?);
        Ok(None)
    }

    /// Asks it to stop (SIGTERM).
    pub(crate) fn stop(&self) {
        if let Some(p) = &self.proc {
            terminate(&p.child);
        }
    }

    /// Waits for it to exit until `deadline`, then kills it.
    pub(crate) fn wait_until(&mut self, deadline: Instant) -> Result<(), FleetError> {
        if let Some(p) = self.proc.as_mut() {
            while p.try_wait()?.is_none() {
                if Instant::now() > deadline {
                    let _ = p.child.kill();
                    let _ = p.child.wait();
                    break;
                }
                std::thread::sleep(Duration::from_millis(50));
            }
        }
        self.proc = None;
        Ok(())
    }
}

/// Starts a fleet process with `threads` rayon threads (0: rayon's default, one per core)
/// and candle's element-wise pool at one thread: that pool spin-waits for work, and beside
/// other processes on the same cores its spinning was a fifth of the learner's samples
/// (docs/BENCHMARKS.md, "Threads of the fleet").
fn spawn(exe: &Path, args: Vec<String>, log: PathBuf, threads: usize) -> Result<Proc, FleetError> {
    let file = std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(&log)
        .map_err(FileError::on("open", &log))?;
    let stdout = file.try_clone().map_err(FileError::on("open", &log))?;
    let mut command = Command::new(exe);
    command.env("CANDLE_NUM_THREADS", "1");
    if threads > 0 {
        command.env("RAYON_NUM_THREADS", threads.to_string());
    }
    command
        .args(&args)
        .stdin(Stdio::null())
        .stdout(stdout)
        .stderr(file);
    die_with_launcher(&mut command);
    let child = command.spawn().map_err(FleetError::Spawn)?;
    Ok(Proc { child, log })
}

/// The child gets SIGTERM when the launcher dies, however it dies (a `kill -9` of
/// `xnavdp train` must not leave a fleet training under pid 1). The launcher spawns every
/// child from its main thread, whose exit is what the kernel watches.
#[cfg(target_os = "linux")]
fn die_with_launcher(command: &mut Command) {
    use std::os::unix::process::CommandExt;
    let launcher = std::process::id();
    // SAFETY: between fork and exec the closure only makes async-signal-safe calls
    // (prctl, getppid, raise) and touches no memory the parent shares.
    unsafe {
        command.pre_exec(move || {
            if libc::prctl(libc::PR_SET_PDEATHSIG, libc::SIGTERM) != 0 {
                return Err(std::io::Error::last_os_error());
            }
            // The launcher may have died before prctl took effect.
            if libc::getppid() as u32 != launcher {
                libc::raise(libc::SIGTERM);
            }
            Ok(())
        });
    }
}

#[cfg(not(target_os = "linux"))]
fn die_with_launcher(_command: &mut Command) {}

/// Asks a child to stop (SIGTERM: iceoryx2 nodes see it as a termination request).
fn terminate(child: &Child) {
    // SAFETY: kill(2) with a pid we own and a valid signal number has no memory effects.
    unsafe {
        libc::kill(child.id() as libc::pid_t, libc::SIGTERM);
    }
}

/// Removes the iceoryx2 resources of dead processes (a killed earlier run, a crashed actor).
pub(crate) fn clean_stale(node: &Node<Ipc>) {
    let state = node.try_cleanup_dead_nodes();
    if state.cleanups > 0 || state.failed_cleanups > 0 {
        tracing::info!(
            "cleaned the iceoryx2 resources of {} dead processes ({} failed)",
            state.cleanups,
            state.failed_cleanups
        );
    }
}

/// The whole lines appended to `path` since `offset` (which moves past them).
fn new_lines(path: &Path, offset: &mut u64) -> Vec<String> {
    let mut lines = Vec::new();
    let Ok(mut file) = std::fs::File::open(path) else {
        return lines;
    };
    if file.seek(SeekFrom::Start(*offset)).is_err() {
        return lines;
    }
    let mut reader = std::io::BufReader::new(file);
    let mut line = Vec::new();
    // Bytes, not text: a line that is not UTF-8 must not stop the tail there.
    while reader.read_until(b'\n', &mut line).is_ok_and(|n| n > 0) && line.ends_with(b"\n") {
        *offset += line.len() as u64;
        lines.push(String::from_utf8_lossy(&line).into_owned());
        line.clear();
    }
    lines
}

/// The learner's warnings (a damaged replay dump on resume) reach the user on the
/// launcher's stderr, not only in its log.
fn forward_warnings(log: &Path, offset: &mut u64, tty: bool) {
    let warnings: Vec<String> = new_lines(log, offset)
        .into_iter()
        .filter(|l| l.contains(" WARN ") || l.contains(" ERROR "))
        .collect();
    if !warnings.is_empty() {
        leave_status_line(tty);
        warnings.iter().for_each(|l| eprint!("{l}"));
    }
}

/// On a terminal the status line has no newline: the next line starts below it.
fn leave_status_line(tty: bool) {
    if tty {
        eprintln!();
    }
}

/// The newest complete line of metrics.jsonl since `offset`.
fn newest_metrics(path: &Path, offset: &mut u64) -> Option<RoundMetrics> {
    new_lines(path, offset)
        .iter()
        .rev()
        .find_map(|l| serde_json::from_str(l).ok())
}

fn status_line(m: &RoundMetrics) -> String {
    let eval = if m.eval_episodes > 0 {
        format!(
            "{:.0}% of {}",
            100.0 * m.eval_successes as f64 / m.eval_episodes as f64,
            m.eval_episodes
        )
    } else {
        "-".into()
    };
    let num = |v: Option<f64>, digits: usize| v.map_or("-".into(), |x| format!("{x:.digits$}"));
    let critic = |f: fn(&TdStats) -> f64, digits| num(m.critic.as_ref().map(f), digits);
    let actor = |f: fn(&ActorStats) -> f64, digits| num(m.actor.as_ref().map(f), digits);
    format!(
        "round {:>4}  v{:<4} updates {:>5}  env steps/s {:>6.0}  replay {:>5}  critic loss {}  q {}  actor loss {}  λ {}  q spread {}  behind kept/all {}/{}  length kept/all {}/{} m  eval SR {eval}  ({:.0} s)",
        m.round,
        m.version,
        m.updates,
        m.env_steps_per_s,
        m.replay,
        critic(|c| c.loss, 3),
        critic(|c| c.q, 2),
        actor(|a| a.loss, 4),
        actor(|a| a.temperature, 2),
        actor(|a| a.q_spread, 3),
        actor(|a| a.backward_kept, 2),
        actor(|a| a.backward_all, 2),
        actor(|a| a.length_kept, 2),
        actor(|a| a.length_all, 2),
        m.seconds,
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A fleet process sees candle's pool at one thread and rayon's at `threads` (for 0,
    /// whatever the launcher had): `env` as the process prints what it was started with
    /// into its log.
    #[test]
    fn fleet_processes_start_with_their_thread_counts() {
        let tmp = tempfile::tempdir().unwrap();
        let inherited = std::env::var("RAYON_NUM_THREADS").ok();
        for threads in [3, 0] {
            let log = tmp.path().join(format!("env-{threads}.log"));
            let mut p = spawn(Path::new("/usr/bin/env"), vec![], log.clone(), threads).unwrap();
            assert!(p.child.wait().unwrap().success());
            let env = std::fs::read_to_string(&log).unwrap();
            let lines: Vec<&str> = env.lines().collect();
            assert!(lines.contains(&"CANDLE_NUM_THREADS=1"), "{env}");
            let rayon = lines
                .iter()
                .find_map(|l| l.strip_prefix("RAYON_NUM_THREADS="))
                .map(str::to_string);
            let want = if threads > 0 {
                Some(threads.to_string())
            } else {
                inherited.clone()
            };
            assert_eq!(rayon, want, "{env}");
        }
    }

    #[test]
    fn the_tail_reads_whole_lines_once_and_survives_bytes_that_are_not_text() {
        let tmp = tempfile::tempdir().unwrap();
        let path = tmp.path().join("metrics.jsonl");
        let mut offset = 0;
        assert!(new_lines(&path, &mut offset).is_empty(), "no file yet");
        std::fs::write(&path, b"{\"round\": 1}\n\xff\xfe\n{\"round\": 2").unwrap();
        let lines = new_lines(&path, &mut offset);
        assert_eq!(lines.len(), 2, "the unfinished third line waits");
        assert_eq!(offset, 16);
        let mut file = std::fs::OpenOptions::new()
            .append(true)
            .open(&path)
            .unwrap();
        std::io::Write::write_all(&mut file, b"}\n").unwrap();
        let m = newest_metrics(&path, &mut offset).unwrap();
        assert_eq!(m.round, 2);
        assert!(new_lines(&path, &mut offset).is_empty());
    }

    #[test]
    fn the_status_line_shows_what_a_round_has_and_dashes_for_what_it_lacks() {
        let m = RoundMetrics {
            round: 51,
            version: 51,
            updates: 408,
            env_steps_per_s: 612.4,
            replay: 900,
            critic: Some(TdStats {
                loss: 0.1234,
                q: -0.5,
                ..TdStats::default()
            }),
            eval_episodes: 4,
            eval_successes: 1,
            seconds: 70.2,
            ..RoundMetrics::default()
        };
        let line = status_line(&m);
        assert!(line.starts_with("round   51  v51"), "{line}");
        assert!(
            line.contains("critic loss 0.123  q -0.50  actor loss -"),
            "{line}"
        );
        assert!(line.contains("eval SR 25% of 4"), "{line}");
        assert!(line.ends_with("(70 s)"), "{line}");
    }
}

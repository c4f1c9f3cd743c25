//! `xnavdp eval`: closed-loop SR/SPL on held-out scenes in the paper's table layout.

use std::path::PathBuf;

use anyhow::{Context, Result};
use clap::Args;
use xnavdp_deploy::critic_probe::{self, ProbeConfig};
use xnavdp_deploy::eval::{EVAL_CANDIDATES, EvalConfig};
use xnavdp_deploy::evaluation::Evaluation;
use xnavdp_deploy::policy_planner::{ChunkScorer, Lookahead};
use xnavdp_deploy::trace::write_traces;
use xnavdp_env::embodiment::Embodiment;
use xnavdp_policy::load::{load_critic, load_policy};
use xnavdp_scenes::virtual_camera::VirtualMount;
use xnavdp_scenes::{RobotId, files::write_file};

use crate::progress::Progress;

#[derive(Args)]
pub struct EvalArgs {
    /// The policy checkpoint to evaluate.
    #[arg(long, conflicts_with = "oracle", required_unless_present = "oracle")]
    checkpoint: Option<PathBuf>,
    /// Evaluate the A* oracle instead: the reference row of the table.
    #[arg(long)]
    oracle: bool,
    #[arg(long, default_value = "test")]
    split: String,
    /// Comma-separated robots (ids or wheeled, quadruped, humanoid).
    #[arg(long, default_value = "dingo,go2,g1")]
    robots: String,
    #[arg(long, default_value_t = 2)]
    episodes_per_scene: usize,
    /// Only the first N scenes of each kind.
    #[arg(long)]
    scenes: Option<usize>,
    /// Only the train scenes that `pretrain` held out of its data with
    /// `data.hold_out_every = N` (the paper preset's 8: 7 scenes), where pretraining
    /// variants are compared without touching the test split.
    #[arg(long, value_name = "N", conflicts_with = "scenes")]
    held_out_every: Option<usize>,
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Simulated inference latency (s): each chunk runs this long before the next.
    #[arg(long, default_value_t = 0.4)]
    latency: f64,
    /// RTC guidance toward the previous chunk (docs/METHOD.md §6, the reference's η and steps).
    #[arg(long, conflicts_with = "oracle")]
    rtc: bool,
    /// Which candidate runs: `filter` (the policy's filtering score, as deployed),
    /// `progress` (the oracle's label on the map: privileged, how good the candidates are
    /// under a perfect selector), `reach` (the same label with its progress read one macro
    /// step along the chunk: privileged), `first` (no selection), `critic` (a training
    /// run's critic: privileged when it reads the cost-to-go), `cost-to-go` (the score
    /// the actor update can use instead of a critic: privileged), `depth` (the label rule on
    /// what the depth image shows: deployable), `filter+depth` (the two scores summed),
    /// `seen-map` (the label on a map of what the depth images showed: deployable with
    /// odometry) or `lookahead` (how the next decisions end in a copy of the simulation:
    /// privileged; see `--lookahead`).
    #[arg(long, default_value = "filter", conflicts_with = "oracle")]
    pick: String,
    /// `--pick lookahead`: decisions the deployed policy drives in each candidate's copy of
    /// the simulation after it, and samples per such decision.
    #[arg(
        long,
        value_name = "DECISIONS,SAMPLES",
        default_value = "5,2",
        conflicts_with = "oracle"
    )]
    lookahead: Lookahead,
    /// Samples per decision that `--pick` chooses among (NavDP's best of N).
    #[arg(long, default_value_t = EVAL_CANDIDATES, conflicts_with = "oracle")]
    candidates: usize,
    /// Write the report here, and every scene × robot job as it finishes to the journal
    /// beside it (JSON with the extension `jobs.jsonl`), from which `--resume` continues.
    #[arg(long)]
    json: Option<PathBuf>,
    /// Continue the evaluation of `--json` that stopped before its end: the jobs in its
    /// journal are kept, the others run; the report is the one a single run gives. The
    /// other arguments must be the stopped evaluation's.
    #[arg(long, requires = "json")]
    resume: bool,
    #[arg(long)]
    markdown: Option<PathBuf>,
    /// Write a top-down PNG of every episode here: the robot's free space, the path it
    /// drove (blue, start green, end red), every committed chunk (orange), collisions
    /// (black) and the goal (ring); the file name ends with the end cause.
    #[arg(long, value_name = "DIR")]
    trace: Option<PathBuf>,
    /// Simulate a robot from this embodiment file (the format of `env/embodiments/*.toml`;
    /// its `id` names the robot) instead of its shipped definition: a variant of a body,
    /// camera mount, control step or drive; its `camera.virtual_forward_m`, or its absence,
    /// decides whether the policy sees through a virtual camera. Repeatable, one file per
    /// robot.
    #[arg(long, value_name = "FILE")]
    embodiment: Vec<PathBuf>,
    /// `ROBOT=M`: the policy sees through a virtual camera at forward offset M (m) from
    /// ROBOT's base, with the real camera's height and pitch, drawn from the episode's last
    /// depth images placed by odometry (docs/METHOD.md, "Virtual camera"); `ROBOT=off`:
    /// through the robot's own camera. Overrides the embodiment's `camera.virtual_forward_m`
    /// (Dingo's is 0.0). Repeatable, one per robot.
    #[arg(long, value_name = "ROBOT=M|off", conflicts_with = "oracle")]
    virtual_camera: Vec<VirtualMount>,
}

pub fn run(args: EvalArgs) -> Result<()> {
    let embodiments = args
        .embodiment
        .iter()
        .map(|path| {
            Embodiment::load(path).with_context(|| format!("--embodiment {}", path.display()))
        })
        .collect::<Result<Vec<_>>>()?;
    let evaluation = Evaluation {
        config: EvalConfig {
            split: args.split.parse().map_err(anyhow::Error::msg)?,
            robots: RobotId::parse_list(&args.robots)?,
            episodes_per_scene: args.episodes_per_scene,
            scenes: args.scenes,
            latency_s: args.latency,
            seed: args.seed,
            embodiments,
            virtual_camera: args.virtual_camera,
        },
        checkpoint: args.checkpoint,
        pick: args.pick.parse().map_err(anyhow::Error::msg)?,
        candidates: args.candidates,
        rtc: args.rtc,
        lookahead: args.lookahead,
        held_out_every: args.held_out_every,
        json: args.json.clone(),
        resume: args.resume,
        traces: args.trace.is_some(),
    };
    let config = &evaluation.config;
    let mut prepared = evaluation.prepare()?;
    // Before minutes of episodes, not after.
    if let Some(dir) = &args.trace {
        std::fs::create_dir_all(dir)
            .with_context(|| format!("--trace: cannot create {}", dir.display()))?;
    }
    eprintln!(
        "evaluating {}: {} robots x {} episodes per scene on the {} split…",
        prepared.method,
        config.robots.len(),
        config.episodes_per_scene,
        config.split.as_str()
    );
    for (e, path) in config.embodiments.iter().zip(&args.embodiment) {
        eprintln!("{} from {}", e.id.as_str(), path.display());
    }
    if evaluation.resume {
        let (done, all) = prepared.jobs();
        eprintln!("resuming: {done} of {all} jobs done");
    }
    let progress = Progress::new("scene × robot jobs");
    let (report, episodes) = prepared.run(&|done, total| progress.tell(done, total))?;
    let table = report.markdown(&prepared.method);
    println!("{table}");
    if let Some(path) = args.json {
        write_file(&path, &serde_json::to_string_pretty(&report)?)?;
    }
    if let Some(path) = args.markdown {
        write_file(&path, &table)?;
    }
    if let Some(dir) = &args.trace {
        let n = write_traces(dir, &prepared.scenes, &episodes)?;
        eprintln!("wrote {n} episode pictures to {}", dir.display());
    }
    Ok(())
}

#[derive(Args)]
pub struct ProbeArgs {
    /// A checkpoint: a training run's (critic and filtering score) or a pretrained base
    /// (filtering score only).
    #[arg(long)]
    checkpoint: PathBuf,
    #[arg(long, default_value = "train")]
    split: String,
    #[arg(long, default_value = "dingo,go2,g1")]
    robots: String,
    /// The first N scenes of each kind.
    #[arg(long, default_value_t = 2)]
    scenes: usize,
    #[arg(long, default_value_t = 2)]
    envs: usize,
    /// Oracle decisions per env.
    #[arg(long, default_value_t = 10)]
    decisions: usize,
    #[arg(long, default_value_t = 16)]
    candidates: usize,
    #[arg(long, default_value_t = 0)]
    seed: u64,
    #[arg(long)]
    json: Option<PathBuf>,
    /// `ROBOT=M`: that robot's policy sees through a virtual camera M m forward of its base;
    /// `ROBOT=off`: through its own camera (as `eval --virtual-camera`).
    #[arg(long, value_name = "ROBOT=M|off")]
    virtual_camera: Vec<VirtualMount>,
}

pub fn probe(args: ProbeArgs) -> Result<()> {
    let policy = load_policy(&args.checkpoint)?;
    let critic = load_critic(&args.checkpoint, &policy)?;
    let config = ProbeConfig {
        split: args.split.parse().map_err(anyhow::Error::msg)?,
        robots: RobotId::parse_list(&args.robots)?,
        scenes: args.scenes,
        envs: args.envs,
        decisions: args.decisions,
        candidates: args.candidates,
        seed: args.seed,
        virtual_camera: args.virtual_camera,
    };
    eprintln!(
        "probing {} of {} on oracle rollouts: {} scenes of each kind x {} robots x {} envs x {} decisions…",
        if critic.is_some() {
            "the critic and the filtering score"
        } else {
            "the filtering score (no critic in this checkpoint)"
        },
        args.checkpoint.display(),
        config.scenes,
        config.robots.len(),
        config.envs,
        config.decisions
    );
    let progress = Progress::new("scene × robot jobs");
    let scorer = critic.as_ref().map(|c| c as &dyn ChunkScorer);
    let r = critic_probe::probe(&policy, scorer, &config, &|done, total| {
        progress.tell(done, total)
    })?;
    println!("{r}");
    if let Some(path) = args.json {
        let value = serde_json::json!({ "config": config, "report": r });
        write_file(&path, &serde_json::to_string_pretty(&value)?)?;
    }
    Ok(())
}

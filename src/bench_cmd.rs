//! `xnavdp bench`: every crate's performance figures as a table and JSON.

use std::path::PathBuf;

use anyhow::{Result, bail};
use clap::Args;

use xnavdp_scenes::bench::Figure;

use crate::scenes_cmd::write_file;

#[derive(Args)]
pub struct BenchArgs {
    /// Also write the figures as JSON here.
    #[arg(long)]
    json: Option<PathBuf>,
    /// Seconds spent on each figure.
    #[arg(long, default_value_t = 2.0)]
    seconds: f64,
}

pub fn bench(args: BenchArgs) -> Result<()> {
    if !(args.seconds.is_finite() && args.seconds > 0.0) {
        bail!("--seconds must be positive, got {}", args.seconds);
    }
    eprintln!("measuring, about {:.0} s per figure…", args.seconds);
    let mut figures = xnavdp_scenes::bench::run(args.seconds);
    figures.extend(xnavdp_actor::bench::run(args.seconds));
    // One thread, as the other figures: the actors run one env loop per core.
    let pool = rayon::ThreadPoolBuilder::new().num_threads(1).build()?;
    let rates = pool.install(|| xnavdp_policy::bench::decision_rates(args.seconds))?;
    let training = pool.install(|| xnavdp_learner::bench::pretrain_rate(32, args.seconds))?;
    let matmul =
        pool.install(|| xnavdp_policy::bench::matmul_flops_per_second(512, args.seconds))?;
    figures.push(Figure::new(
        "policy decisions/s per core, 16 candidates x 10 denoising steps, batch of 8 states",
        rates.batch8,
        "decisions/s",
        "one state per call",
        rates.single,
    ));
    figures.push(Figure::new(
        "policy sampling FLOP/s per core (batch of 8 states)",
        rates.batch8_flops,
        "FLOP/s",
        "512x512 f32 matmul",
        matmul,
    ));
    figures.push(Figure::new(
        "pretraining samples/s per core (batch 32, both branches + filtering score)",
        training.samples_per_second,
        "samples/s",
        "sampling decisions/s, batch of 8",
        rates.batch8,
    ));
    figures.push(Figure::new(
        "pretraining FLOP/s per core (forward + backward)",
        training.flops,
        "FLOP/s",
        "512x512 f32 matmul",
        matmul,
    ));
    println!("{}", xnavdp_scenes::bench::table(&figures));
    if let Some(path) = args.json {
        write_file(&path, &serde_json::to_string_pretty(&figures)?)?;
        println!("wrote {}", path.display());
    }
    Ok(())
}

//! `xnavdp bench`: every crate's performance figures as a table and JSON.

use std::path::PathBuf;

use anyhow::{Result, bail};
use clap::Args;

use xnavdp_scenes::bench::Figure;

use xnavdp_scenes::files::write_file;

#[derive(Args)]
pub struct BenchArgs {
    /// `ipc`: only the transport figures (iceoryx2 against memcpy and a Unix socket);
    /// `serve`: only the inference server's (HTTP against the same decision in-process).
    what: Option<String>,
    /// The checkpoint the `serve` figures load.
    #[arg(long, default_value = "checkpoints/navdp-tiny.safetensors")]
    checkpoint: PathBuf,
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
    if let Some(what) = &args.what {
        return match what.as_str() {
            "ipc" => ipc(&args),
            "serve" => serve(&args),
            _ => bail!(
                "unknown benchmark `{what}` (expected ipc, serve, or nothing for all figures)"
            ),
        };
    }
    eprintln!("measuring, about {:.0} s per figure…", args.seconds);
    let mut figures = xnavdp_scenes::bench::run(args.seconds);
    figures.extend(xnavdp_env::bench::run(args.seconds));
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

/// The server figures: `/pointgoal_step` at batch 1 and 8 over loopback HTTP, one client.
fn serve(args: &BenchArgs) -> Result<()> {
    let mut figures = Vec::new();
    for batch in [1, 8] {
        let policy = xnavdp_policy::load::load_policy(&args.checkpoint)?;
        let (http, direct) =
            xnavdp_deploy::server::bench::pointgoal_rates(policy, batch, args.seconds)
                .map_err(anyhow::Error::msg)?;
        let what = format!("/pointgoal_step, batch {batch}, 8 candidates");
        let direct_name = "the same decision in-process";
        figures.push(Figure::new(
            &format!("{what}: requests/s"),
            http.per_second,
            "requests/s",
            direct_name,
            direct.per_second,
        ));
        figures.push(Figure::new(
            &format!("{what}: p50 latency"),
            http.p50_ms,
            "ms",
            direct_name,
            direct.p50_ms,
        ));
        figures.push(Figure::new(
            &format!("{what}: p99 latency"),
            http.p99_ms,
            "ms",
            direct_name,
            direct.p99_ms,
        ));
    }
    println!("{}", xnavdp_scenes::bench::table(&figures));
    if let Some(path) = &args.json {
        write_file(path, &serde_json::to_string_pretty(&figures)?)?;
        println!("wrote {}", path.display());
    }
    Ok(())
}

/// The transport figures: `n` transitions and the real weight blob.
fn ipc(args: &BenchArgs) -> Result<()> {
    use xnavdp_policy::config::PolicyConfig;
    use xnavdp_policy::critic::TwinCritic;
    use xnavdp_policy::model::Policy;
    let config = PolicyConfig::default();
    let policy = Policy::new(config.clone(), &candle_core::Device::Cpu)?;
    let critic = TwinCritic::new(&config, 0, &candle_core::Device::Cpu)?;
    let vars = xnavdp_policy::weights::broadcast_vars(&policy, &critic)?;
    let weight_bytes = xnavdp_policy::weights::byte_len(&vars);
    let n = (20_000.0 * args.seconds) as usize;
    let r =
        xnavdp_learner::bench::ipc_rates(n.max(1000), weight_bytes).map_err(anyhow::Error::msg)?;
    let gb = |rate: f64| rate * r.record_bytes as f64 / 1e9;
    let figures = vec![
        Figure::new(
            &format!(
                "transitions/s through iceoryx2 ({} B records, loan + write in place)",
                r.record_bytes
            ),
            r.iceoryx2_transitions_per_s,
            "transitions/s",
            "memcpy of the same record",
            r.memcpy_transitions_per_s,
        ),
        Figure::new(
            "transitions/s through iceoryx2",
            r.iceoryx2_transitions_per_s,
            "transitions/s",
            "a Unix socket copy between two threads",
            r.unix_socket_transitions_per_s,
        ),
        Figure::new(
            "GB/s through iceoryx2",
            gb(r.iceoryx2_transitions_per_s),
            "GB/s",
            "Unix socket GB/s",
            gb(r.unix_socket_transitions_per_s),
        ),
        Figure::new(
            &format!("weight broadcast, {} B blob, ms", r.weight_bytes),
            r.iceoryx2_weight_broadcast_s * 1e3,
            "ms",
            "memcpy of the blob, ms",
            r.memcpy_weight_s * 1e3,
        ),
    ];
    println!("{}", xnavdp_scenes::bench::table(&figures));
    if let Some(path) = &args.json {
        write_file(path, &serde_json::to_string_pretty(&figures)?)?;
        println!("wrote {}", path.display());
    }
    Ok(())
}

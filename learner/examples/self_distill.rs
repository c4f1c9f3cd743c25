//! What the actor update does to the policy, offline, on the states of a run's replay dump,
//! with the policy's own unperturbed samples as the candidates:
//!
//! - `sft`: uniform weights (k random candidates per state), so the weights carry nothing;
//! - `goal`: GQRM's group normalisation, top-k and exp weights on a known score instead of
//!   a critic: how much closer to the goal a candidate's end point is (m), which ignores
//!   obstacles but is never noise.
//!
//! Every 25 updates: the mean path length, reach (distance to the end point) and goal gain
//! of the policy's samples on a fixed set of states. With lr 0 they stay put (the baseline).
//!
//!   cargo run --release -p xnavdp-learner --example self_distill -- \
//!       checkpoints/navdp-tiny.safetensors runs/quick/replay/shard-0.mcap sft|goal \
//!       [updates] [lr] [rl|ft|embodiment] [anchor]
//!
//! The third optional argument restricts which of the RL-trainable variables change; the
//! fourth is the anchor's weight β (`learner.actor.anchor`, 0 = off).

use anyhow::{Context, Result, bail};
use candle_core::Var;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use xnavdp_learner::dump::read_transitions;
use xnavdp_learner::gqrm::{
    Anchor, GqrmConfig, Groups, Method, candidate_weights, draw_groups, normalised_scores,
    weighted_denoising_loss,
};
use xnavdp_learner::optim::{Adam, clip_grad_norm};
use xnavdp_learner::replay::Shard;
use xnavdp_policy::model::Mode;
use xnavdp_policy::perturb::PerturbConfig;
use xnavdp_shm_protocol::Transition;

/// Per state, per candidate: |goal| − |goal − end| in metres.
fn goal_gain(groups: &Groups, states: &[&Transition], scale: f64) -> Result<Vec<Vec<f32>>> {
    let x = groups.x0.to_vec3::<f32>()?;
    Ok(x.chunks(groups.candidates)
        .zip(states)
        .map(|(cands, t)| {
            let g = [f64::from(t.goal[0]), f64::from(t.goal[1])];
            cands
                .iter()
                .map(|c| {
                    let end = c.iter().fold([0.0f64; 2], |e, d| {
                        [
                            e[0] + f64::from(d[0]) / scale,
                            e[1] + f64::from(d[1]) / scale,
                        ]
                    });
                    (g[0].hypot(g[1]) - (g[0] - end[0]).hypot(g[1] - end[1])) as f32
                })
                .collect()
        })
        .collect())
}

fn main() -> Result<()> {
    let args: Vec<String> = std::env::args().collect();
    let [_, checkpoint, dump, mode, rest @ ..] = args.as_slice() else {
        bail!(
            "usage: self_distill CHECKPOINT SHARD.mcap sft|goal [updates] [lr] [rl|ft|embodiment] \
             [anchor]"
        );
    };
    let method = match mode.as_str() {
        "sft" => Method::Sft,
        "goal" => Method::Gqrm,
        other => bail!("unknown mode {other:?} (sft or goal)"),
    };
    let updates: usize = rest.first().map_or(Ok(100), |s| s.parse())?;
    let lr: f64 = rest.get(1).map_or(Ok(3e-5), |s| s.parse())?;
    let anchor_weight: f64 = rest.get(3).map_or(Ok(0.0), |s| s.parse())?;
    let policy = xnavdp_policy::load::load_policy(checkpoint.as_ref())?;
    let start = policy.deep_copy()?;
    let anchor = (anchor_weight > 0.0).then_some(Anchor {
        start: &start,
        weight: anchor_weight,
    });
    let transitions = read_transitions(dump.as_ref())?;
    let envs = transitions
        .iter()
        .map(|t| t.header.env_id as usize + 1)
        .max()
        .context("the dump holds no transitions")?;
    let mut shard = Shard::new(envs, 250);
    for t in &transitions {
        shard.refill(t);
    }
    // The quick preset's actor update.
    let config = GqrmConfig {
        method,
        candidates: 16,
        samples: 16,
        states: 8,
        top_k: 3,
        ..GqrmConfig::default()
    };
    let none = PerturbConfig::named("none").context("the `none` exploration")?;
    // Which of the RL-trainable variables the update may change: all of them (`rl`), the
    // fine-tuned decoder only (`ft`) or the embodiment modules only (`embodiment`).
    let trained = rest.get(2).map_or("rl", String::as_str);
    let vars: Vec<Var> = match trained {
        "rl" => policy.trainable_vars(Mode::Rl)?,
        "ft" | "embodiment" => {
            let prefix = format!("{trained}.");
            let data = policy
                .varmap()
                .data()
                .lock()
                .map_err(|_| anyhow::anyhow!("variable map lock poisoned"))?;
            let mut named: Vec<_> = data
                .iter()
                .filter(|(n, _)| n.starts_with(&prefix))
                .collect();
            named.sort_by(|a, b| a.0.cmp(b.0));
            named.into_iter().map(|(_, v)| v.clone()).collect()
        }
        other => bail!("unknown variable set {other:?} (rl, ft or embodiment)"),
    };
    let mut opt = Adam::new(vars.clone(), Default::default())?;
    let probe: Vec<&Transition> = shard.iter().step_by(7).take(32).collect();
    let scale = policy.config().action_scale;
    let mut rng = ChaCha8Rng::seed_from_u64(0);
    println!("update  loss    the policy's samples: path length, reach, goal gain (m)");
    for u in 0..=updates {
        let mut loss = f64::NAN;
        if u > 0 {
            let states: Vec<&Transition> = shard
                .sample(config.states, &mut rng)
                .into_iter()
                .map(|s| s.transition)
                .collect();
            let groups = draw_groups(&policy, &policy, &states, &config, &none, rng.random())?;
            let q = goal_gain(&groups, &states, scale)?;
            let z = normalised_scores(&q, &config);
            let w = candidate_weights(&q, &z, config.temperature, &config, &mut rng);
            let slots = states.len() * config.top_k;
            if let Some(l) =
                weighted_denoising_loss(&policy, &groups, &w, slots, rng.random(), anchor)?
            {
                loss = f64::from(l.total.to_scalar::<f32>()?);
                let mut grads = l.total.backward()?;
                clip_grad_norm(&mut grads, &vars, config.grad_clip)?;
                opt.step(&grads, lr)?;
            }
        }
        if u % 25 == 0 {
            let groups = draw_groups(&policy, &policy, &probe, &config, &none, 7)?;
            let shapes = groups.shapes(scale)?;
            let n = shapes.iter().flatten().count() as f64;
            let mean = |f: fn(&xnavdp_learner::gqrm::Shape) -> f64| {
                shapes.iter().flatten().map(f).sum::<f64>() / n
            };
            let gain: f64 = goal_gain(&groups, &probe, scale)?
                .iter()
                .flatten()
                .map(|&g| f64::from(g))
                .sum::<f64>()
                / n;
            println!(
                "{u:>6}  {loss:>6.4}  {:>6.3}  {:>6.3}  {gain:>6.3}",
                mean(|s| s.length_m),
                mean(|s| s.reach_m)
            );
        }
    }
    Ok(())
}

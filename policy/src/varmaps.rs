//! Seeded variable maps: a [`VarMap`] backend that draws new variables from a ChaCha RNG seeded
//! by `PolicyConfig::seed`, and the copy of one name prefix's variables under another.

use std::sync::Mutex;

use candle_core::{DType, Device, Shape, Tensor, Var};
use candle_nn::init::NormalOrUniform;
use candle_nn::var_builder::SimpleBackend;
use candle_nn::{Init, VarBuilder, VarMap};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::config::PolicyError;
use crate::diffusion::standard_normal;

/// A [`VarMap`] backend that creates missing variables from a seeded RNG, so that
/// `PolicyConfig::seed` fixes the initialisation (candle cannot seed its CPU generator).
struct SeededVarMap {
    varmap: VarMap,
    rng: Mutex<ChaCha8Rng>,
}

/// Draws `shape`'s values from `init` (the same distributions as candle's `Init::var`).
pub(crate) fn init_values(init: Init, shape: &Shape, rng: &mut ChaCha8Rng) -> Vec<f32> {
    let n = shape.elem_count();
    let uniform = |rng: &mut ChaCha8Rng, lo: f64, up: f64| {
        (0..n)
            .map(|_| (lo + (up - lo) * rng.random::<f64>()) as f32)
            .collect()
    };
    let normal = |rng: &mut ChaCha8Rng, mean: f64, stdev: f64| {
        (0..n)
            .map(|_| (mean + stdev * standard_normal(rng)) as f32)
            .collect()
    };
    match init {
        Init::Const(v) => vec![v as f32; n],
        Init::Uniform { lo, up } => uniform(rng, lo, up),
        Init::Randn { mean, stdev } => normal(rng, mean, stdev),
        Init::Kaiming {
            dist,
            fan,
            non_linearity,
        } => {
            let std = non_linearity.gain() / (fan.for_shape(shape) as f64).sqrt();
            match dist {
                NormalOrUniform::Uniform => {
                    let bound = 3f64.sqrt() * std;
                    uniform(rng, -bound, bound)
                }
                NormalOrUniform::Normal => normal(rng, 0.0, std),
            }
        }
    }
}

/// A builder whose new variables land in `varmap`, initialised from a ChaCha RNG seeded
/// with `seed` in creation order (candle's own initialisers draw from an unseeded RNG).
pub(crate) fn seeded_builder(varmap: &VarMap, seed: u64, device: &Device) -> VarBuilder<'static> {
    let backend = SeededVarMap {
        varmap: varmap.clone(),
        rng: Mutex::new(ChaCha8Rng::seed_from_u64(seed)),
    };
    VarBuilder::from_backend(Box::new(backend), DType::F32, device.clone())
}

impl SimpleBackend for SeededVarMap {
    fn get(
        &self,
        s: Shape,
        name: &str,
        init: Init,
        dtype: DType,
        dev: &Device,
    ) -> candle_core::Result<Tensor> {
        let poisoned = |_| candle_core::Error::Msg("policy variable map lock poisoned".into());
        let mut data = self.varmap.data().lock().map_err(poisoned)?;
        if let Some(var) = data.get(name) {
            if var.shape() != &s {
                candle_core::bail!("shape mismatch on {name}: {s:?} <> {:?}", var.shape());
            }
            return Ok(var.as_tensor().clone());
        }
        let values = {
            let mut rng = self
                .rng
                .lock()
                .map_err(|_| candle_core::Error::Msg("policy init rng lock poisoned".into()))?;
            init_values(init, &s, &mut rng)
        };
        let tensor = Tensor::from_vec(values, s, dev)?.to_dtype(dtype)?;
        let var = Var::from_tensor(&tensor)?;
        let out = var.as_tensor().clone();
        data.insert(name.to_string(), var);
        Ok(out)
    }

    fn get_unchecked(
        &self,
        name: &str,
        _dtype: DType,
        _dev: &Device,
    ) -> candle_core::Result<Tensor> {
        candle_core::bail!("the policy's variable map has no unchecked access ({name})")
    }

    fn contains_tensor(&self, name: &str) -> bool {
        self.varmap
            .data()
            .lock()
            .is_ok_and(|data| data.contains_key(name))
    }
}

/// Copies every `from` variable to the same name under `to`: sets existing variables, creates
/// missing ones as fresh storage (never aliasing the source).
pub(crate) fn copy_prefix(varmap: &VarMap, from: &str, to: &str) -> Result<(), PolicyError> {
    let mut data = varmap
        .data()
        .lock()
        .map_err(|_| PolicyError::InvalidRequest("variable map lock poisoned".into()))?;
    let sources: Vec<(String, Tensor)> = data
        .iter()
        .filter_map(|(name, var)| {
            name.strip_prefix(from)
                .map(|rest| (format!("{to}{rest}"), var.as_tensor().detach()))
        })
        .collect();
    for (name, value) in sources {
        match data.get(&name) {
            Some(var) => var.set(&value)?,
            None => {
                data.insert(name, Var::from_tensor(&value)?);
            }
        }
    }
    Ok(())
}

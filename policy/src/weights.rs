//! Flat weight blobs for the broadcast from learner to actors: the f32 little-endian bytes
//! of a list of variables, in the list's order (both sides derive the list from the same
//! config, sorted by name, so no names travel).

use candle_core::{DType, Tensor, Var};

use crate::config::PolicyError;
use crate::critic::TwinCritic;
use crate::model::{Mode, Policy};

/// What the learner broadcasts to the actors: the RL-trained policy parts (fine-tuned
/// decoder, embodiment modules) and the online critics, in that order.
pub fn broadcast_vars(policy: &Policy, critic: &TwinCritic) -> Result<Vec<Var>, PolicyError> {
    let mut vars = policy.trainable_vars(Mode::Rl)?;
    vars.extend(critic.trainable_vars()?);
    Ok(vars)
}

/// Bytes a blob of `vars` takes.
pub fn byte_len(vars: &[Var]) -> usize {
    vars.iter().map(|v| 4 * v.elem_count()).sum()
}

/// Writes every variable's values into `out` (which must be [`byte_len`] long).
pub fn write(vars: &[Var], out: &mut [u8]) -> Result<(), PolicyError> {
    if out.len() != byte_len(vars) {
        return Err(PolicyError::InvalidRequest(format!(
            "weight blob buffer of {} bytes, the variables need {}",
            out.len(),
            byte_len(vars)
        )));
    }
    let mut at = 0;
    for v in vars {
        let values = v
            .as_tensor()
            .to_dtype(DType::F32)?
            .flatten_all()?
            .to_vec1::<f32>()?;
        for x in values {
            out[at..at + 4].copy_from_slice(&x.to_le_bytes());
            at += 4;
        }
    }
    Ok(())
}

/// Sets every variable from a blob written by [`write`] for the same list; checks the length
/// first and leaves the variables alone when it is wrong.
pub fn read(vars: &[Var], bytes: &[u8]) -> Result<(), PolicyError> {
    if bytes.len() != byte_len(vars) {
        return Err(PolicyError::InvalidRequest(format!(
            "weight blob of {} bytes, the variables need {}",
            bytes.len(),
            byte_len(vars)
        )));
    }
    let mut at = 0;
    for v in vars {
        let n = v.elem_count();
        let values: Vec<f32> = bytes[at..at + 4 * n]
            .chunks_exact(4)
            .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
            .collect();
        at += 4 * n;
        let t = Tensor::from_vec(values, v.shape(), v.device())?.to_dtype(v.dtype())?;
        v.set(&t)?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::PolicyConfig;
    use crate::model::{Mode, Policy};

    #[test]
    fn a_blob_moves_the_rl_weights_between_two_policies_exactly() {
        let config = PolicyConfig::tiny();
        let a = Policy::new(config.clone(), &candle_core::Device::Cpu).unwrap();
        let b = Policy::new(
            PolicyConfig { seed: 9, ..config },
            &candle_core::Device::Cpu,
        )
        .unwrap();
        let (va, vb) = (
            a.trainable_vars(Mode::Rl).unwrap(),
            b.trainable_vars(Mode::Rl).unwrap(),
        );
        let mut blob = vec![0u8; byte_len(&va)];
        write(&va, &mut blob).unwrap();
        read(&vb, &blob).unwrap();
        for (x, y) in va.iter().zip(&vb) {
            let (x, y) = (x.flatten_all().unwrap(), y.flatten_all().unwrap());
            assert_eq!(x.to_vec1::<f32>().unwrap(), y.to_vec1::<f32>().unwrap());
        }
        assert!(read(&vb, &blob[1..]).is_err());
        assert!(write(&va, &mut blob[1..]).is_err());
    }
}

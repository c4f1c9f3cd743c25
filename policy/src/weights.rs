//! Flat weight blobs for the broadcast from learner to actors: the f32 little-endian bytes
//! of a list of variables, in the list's order (both sides derive the list from the same
//! config, sorted by name, so no names travel).

use std::mem::MaybeUninit;

use candle_core::{CpuStorage, DType, Storage, Tensor, Var};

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

/// Writes every variable's values into `out` (which must be [`byte_len`] long): when it
/// returns `Ok`, every byte of `out` is written. `out` may be uninitialised (a loaned
/// shared-memory blob), so the broadcast copies each value once, straight from the
/// variable's storage; `each` sees every variable's values just after they are written
/// (while they are in cache: the learner's checksum).
pub fn write(
    vars: &[Var],
    out: &mut [MaybeUninit<u8>],
    mut each: impl FnMut(&[f32]),
) -> Result<(), PolicyError> {
    if out.len() != byte_len(vars) {
        return Err(PolicyError::InvalidRequest(format!(
            "weight blob buffer of {} bytes, the variables need {}",
            out.len(),
            byte_len(vars)
        )));
    }
    let mut at = 0;
    for v in vars {
        let n = 4 * v.elem_count();
        let dst = &mut out[at..at + n];
        let (storage, layout) = v.as_tensor().storage_and_layout();
        if let (Storage::Cpu(CpuStorage::F32(all)), Some((start, end))) =
            (&*storage, layout.contiguous_offsets())
        {
            write_le(&all[start..end], dst);
            each(&all[start..end]);
        } else {
            drop(storage);
            let values = v.as_tensor().to_dtype(DType::F32)?.flatten_all()?;
            let values = values.to_vec1::<f32>()?;
            write_le(&values, dst);
            each(&values);
        }
        at += n;
    }
    Ok(())
}

/// `values` as little-endian bytes into `out` (4 bytes each).
fn write_le(values: &[f32], out: &mut [MaybeUninit<u8>]) {
    for (dst, x) in out.chunks_exact_mut(4).zip(values) {
        for (d, b) in dst.iter_mut().zip(x.to_le_bytes()) {
            d.write(b);
        }
    }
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
        let mut blob = vec![MaybeUninit::new(0u8); byte_len(&va)];
        let mut seen = 0;
        write(&va, &mut blob, |v| seen += v.len()).unwrap();
        assert_eq!(4 * seen, blob.len());
        // SAFETY: every byte was initialised (to 0, then by `write`).
        let blob: Vec<u8> = blob.iter().map(|b| unsafe { b.assume_init() }).collect();
        read(&vb, &blob).unwrap();
        for (x, y) in va.iter().zip(&vb) {
            let (x, y) = (x.flatten_all().unwrap(), y.flatten_all().unwrap());
            assert_eq!(x.to_vec1::<f32>().unwrap(), y.to_vec1::<f32>().unwrap());
        }
        assert!(read(&vb, &blob[1..]).is_err());
        let mut short = vec![MaybeUninit::new(0u8); blob.len() - 1];
        assert!(write(&va, &mut short, |_| {}).is_err());
    }
}

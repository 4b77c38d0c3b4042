//! Variable stores on disk and in place: safetensors files written atomically, read back
//! with name and shape checks, and the Polyak / EMA average of two stores.

use crate::error::{DiceError, Result};
use std::path::Path;
use tch::nn::VarStore;
use tch::{Device, Tensor};

/// Writes named tensors to `path` atomically (temporary file + rename).
pub fn write_tensors(tensors: &[(String, Tensor)], path: &Path) -> Result<()> {
    let tmp = path.with_extension("safetensors.tmp");
    let cpu: Vec<(String, Tensor)> = tensors
        .iter()
        .map(|(n, t)| (n.clone(), t.to_device(Device::Cpu).contiguous()))
        .collect();
    Tensor::write_safetensors(&cpu, &tmp)?;
    std::fs::rename(&tmp, path).map_err(|e| DiceError::io(path, e))
}

/// Writes every variable of `vs` to `path` atomically.
pub fn save_var_store(vs: &VarStore, path: &Path) -> Result<()> {
    let mut named: Vec<(String, Tensor)> = vs.variables().into_iter().collect();
    named.sort_by(|a, b| a.0.cmp(&b.0));
    write_tensors(&named, path)
}

pub(crate) fn read_tensors(path: &Path) -> Result<Vec<(String, Tensor)>> {
    if !path.exists() {
        // A manifest names this file, so its absence is damage, not a wrong name.
        return Err(DiceError::Corrupt {
            path: path.display().to_string(),
            reason: "missing (the manifest lists it)".into(),
        });
    }
    Tensor::read_safetensors(path).map_err(|e| DiceError::Corrupt {
        path: path.display().to_string(),
        reason: e.to_string(),
    })
}

/// Copies the tensors of a safetensors file into `vs` (names and shapes must match; the
/// dtype converts to the store's).
pub fn load_var_store(vs: &mut VarStore, path: &Path) -> Result<()> {
    let tensors = read_tensors(path)?;
    let vars = vs.variables();
    for (name, dst) in &vars {
        let src = tensors
            .iter()
            .find(|(n, _)| n == name)
            .map(|(_, t)| t)
            .ok_or_else(|| DiceError::Corrupt {
                path: path.display().to_string(),
                reason: format!("missing tensor `{name}`"),
            })?;
        if src.size() != dst.size() {
            return Err(DiceError::Corrupt {
                path: path.display().to_string(),
                reason: format!(
                    "`{name}`: expected shape {:?}, got {:?}",
                    dst.size(),
                    src.size()
                ),
            });
        }
        tch::no_grad(|| dst.shallow_clone().copy_(src));
    }
    Ok(())
}

/// Polyak averaging `target <- (1 - tau) target + tau online`, variable by variable (also
/// the EMA of pretraining with `tau = 1 - decay`).
pub fn polyak_update(target: &VarStore, online: &VarStore, tau: f64) {
    let src = online.variables();
    tch::no_grad(|| {
        for (name, mut dst) in target.variables() {
            if let Some(s) = src.get(&name) {
                let _ = dst.g_mul_scalar_(1.0 - tau).g_add_(&(s * tau));
            }
        }
    });
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn polyak_update_moves_target_by_tau() {
        let target = VarStore::new(Device::Cpu);
        let online = VarStore::new(Device::Cpu);
        let w_t = target.root().var("w", &[2], tch::nn::Init::Const(0.0));
        let _w_o = online.root().var("w", &[2], tch::nn::Init::Const(10.0));
        polyak_update(&target, &online, 0.01);
        let v = Vec::<f32>::try_from(&w_t).unwrap();
        assert!(v.iter().all(|v| (v - 0.1).abs() < 1e-6), "{v:?}");
    }
}

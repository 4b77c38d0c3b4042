//! Min-max normalisation of observations and actions to [-1, 1] with statistics from the
//! demonstrations (docs/ALGORITHM.md, "Objects"); the statistics travel with every checkpoint.

use crate::error::{DiceError, Result};
use serde::{Deserialize, Serialize};
use std::path::Path;

/// Below this range a coordinate is treated as constant (maps to 0, no division by ~0).
const MIN_RANGE: f32 = 1e-6;

/// Per-coordinate bounds of one quantity.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct MinMax {
    /// Lower bounds.
    pub lo: Vec<f32>,
    /// Upper bounds.
    pub hi: Vec<f32>,
}

impl MinMax {
    /// Bounds of the rows of `data` (`dim` columns).
    pub fn fit(data: &[f32], dim: usize) -> Result<Self> {
        if dim == 0 || data.is_empty() || !data.len().is_multiple_of(dim) {
            return Err(DiceError::invalid(
                "normalisation data",
                format!("a non-empty multiple of {dim} values"),
                data.len(),
            ));
        }
        let mut lo = vec![f32::INFINITY; dim];
        let mut hi = vec![f32::NEG_INFINITY; dim];
        for row in data.chunks_exact(dim) {
            for (j, &v) in row.iter().enumerate() {
                lo[j] = lo[j].min(v);
                hi[j] = hi[j].max(v);
            }
        }
        Ok(Self { lo, hi })
    }

    /// The identity map on [-1, 1].
    pub fn identity(dim: usize) -> Self {
        Self {
            lo: vec![-1.0; dim],
            hi: vec![1.0; dim],
        }
    }

    /// Dimension.
    pub fn dim(&self) -> usize {
        self.lo.len()
    }

    /// `2 (x - lo) / (hi - lo) - 1` in place, row-major with `dim` columns.
    pub fn normalize(&self, x: &mut [f32]) {
        let d = self.dim();
        for (i, v) in x.iter_mut().enumerate() {
            let (lo, hi) = (self.lo[i % d], self.hi[i % d]);
            let range = hi - lo;
            *v = if range < MIN_RANGE {
                0.0
            } else {
                2.0 * (*v - lo) / range - 1.0
            };
        }
    }

    /// Inverse of [`MinMax::normalize`] in place.
    pub fn denormalize(&self, x: &mut [f32]) {
        let d = self.dim();
        for (i, v) in x.iter_mut().enumerate() {
            let (lo, hi) = (self.lo[i % d], self.hi[i % d]);
            *v = if hi - lo < MIN_RANGE {
                lo
            } else {
                (*v + 1.0) * 0.5 * (hi - lo) + lo
            };
        }
    }
}

/// Observation and action normalisers of one agent.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Normalizer {
    /// Observation bounds.
    pub obs: MinMax,
    /// Per-step action bounds (applied to every step of a chunk).
    pub act: MinMax,
}

impl Normalizer {
    /// Fits both from demonstration rows.
    pub fn fit(obs: &[f32], obs_dim: usize, actions: &[f32], act_dim: usize) -> Result<Self> {
        Ok(Self {
            obs: MinMax::fit(obs, obs_dim)?,
            act: MinMax::fit(actions, act_dim)?,
        })
    }

    /// Reads a normaliser from a JSON file (`{"obs": {"lo": [..], "hi": [..]}, "act":
    /// {..}}`, the manifest's layout) and checks its widths and bounds; `field` names the
    /// config key in errors.
    pub fn read(path: &Path, obs_dim: usize, act_dim: usize, field: &str) -> Result<Self> {
        let text = std::fs::read_to_string(path).map_err(|e| DiceError::io(path, e))?;
        let norm: Self = serde_json::from_str(&text).map_err(|e| {
            DiceError::invalid(
                field,
                "JSON {\"obs\": {\"lo\", \"hi\"}, \"act\": {\"lo\", \"hi\"}}",
                format!("{}: {e}", path.display()),
            )
        })?;
        for (what, mm, dim) in [("obs", &norm.obs, obs_dim), ("act", &norm.act, act_dim)] {
            if mm.lo.len() != dim || mm.hi.len() != dim {
                return Err(DiceError::invalid(
                    format!("{field} {what}.lo/hi"),
                    format!("{dim} values each"),
                    format!("{} and {}", mm.lo.len(), mm.hi.len()),
                ));
            }
            if let Some(j) = (0..dim)
                .find(|&j| !(mm.lo[j].is_finite() && mm.hi[j].is_finite() && mm.lo[j] <= mm.hi[j]))
            {
                return Err(DiceError::invalid(
                    format!("{field} {what}.lo/hi[{j}]"),
                    "finite lo <= hi",
                    format!("{} / {}", mm.lo[j], mm.hi[j]),
                ));
            }
        }
        Ok(norm)
    }

    /// Identity normalisers (data already in [-1, 1]).
    pub fn identity(obs_dim: usize, act_dim: usize) -> Self {
        Self {
            obs: MinMax::identity(obs_dim),
            act: MinMax::identity(act_dim),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn minmax_maps_demo_range_to_unit_box_and_back() {
        let data = [0.0, 10.0, 2.0, 30.0, 1.0, 20.0];
        let mm = MinMax::fit(&data, 2).unwrap();
        let mut x = data;
        mm.normalize(&mut x);
        assert_eq!(x, [-1.0, -1.0, 1.0, 1.0, 0.0, 0.0]);
        mm.denormalize(&mut x);
        assert_eq!(x, data);
    }

    #[test]
    fn a_normaliser_file_is_read_and_checked() {
        let dir = std::env::temp_dir().join(format!("dice-norm-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("n.json");
        let good = Normalizer {
            obs: MinMax::fit(&[0.0, 1.0, 2.0, 3.0], 2).unwrap(),
            act: MinMax::identity(1),
        };
        std::fs::write(&path, serde_json::to_string(&good).unwrap()).unwrap();
        assert_eq!(
            Normalizer::read(&path, 2, 1, "prior.normalizer").unwrap(),
            good
        );
        let e = Normalizer::read(&path, 3, 1, "prior.normalizer").unwrap_err();
        assert!(e.to_string().contains("prior.normalizer obs.lo/hi"), "{e}");
        std::fs::write(
            &path,
            r#"{"obs": {"lo": [1, 0], "hi": [0, 1]}, "act": {"lo": [0], "hi": [1]}}"#,
        )
        .unwrap();
        let e = Normalizer::read(&path, 2, 1, "prior.normalizer").unwrap_err();
        assert!(e.to_string().contains("obs.lo/hi[0]"), "{e}");
        std::fs::write(&path, "{").unwrap();
        let e = Normalizer::read(&path, 2, 1, "prior.normalizer").unwrap_err();
        assert!(e.to_string().contains("prior.normalizer"), "{e}");
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn constant_coordinates_map_to_zero() {
        let mm = MinMax::fit(&[5.0, 5.0], 1).unwrap();
        let mut x = [5.0];
        mm.normalize(&mut x);
        assert_eq!(x, [0.0]);
        mm.denormalize(&mut x);
        assert_eq!(x, [5.0]);
    }
}

//! The MLP used by the residual actor: each hidden layer Linear -> LayerNorm -> GELU, then a
//! linear output (docs/ALGORITHM.md, "Objects").

use tch::nn::{self, Module};
use tch::Tensor;

/// Feed-forward network `Linear -> LayerNorm -> GELU` per hidden layer, linear output.
#[derive(Debug)]
pub struct Mlp {
    hidden: Vec<(nn::Linear, nn::LayerNorm)>,
    out: nn::Linear,
}

impl Mlp {
    /// Builds the network under `p`; `zero_init` zeroes the output layer.
    pub fn new(
        p: &nn::Path,
        input: usize,
        hidden: &[usize],
        output: usize,
        zero_init: bool,
    ) -> Self {
        let mut layers = Vec::with_capacity(hidden.len());
        let mut width = input as i64;
        for (i, &h) in hidden.iter().enumerate() {
            let lin = nn::linear(p / format!("l{i}"), width, h as i64, Default::default());
            let ln = nn::layer_norm(p / format!("ln{i}"), vec![h as i64], Default::default());
            layers.push((lin, ln));
            width = h as i64;
        }
        let cfg = if zero_init {
            nn::LinearConfig {
                ws_init: nn::Init::Const(0.0),
                bs_init: Some(nn::Init::Const(0.0)),
                bias: true,
            }
        } else {
            Default::default()
        };
        let out = nn::linear(p / "out", width, output as i64, cfg);
        Self {
            hidden: layers,
            out,
        }
    }
}

impl Module for Mlp {
    fn forward(&self, x: &Tensor) -> Tensor {
        let h = self.hidden.iter().fold(x.shallow_clone(), |h, (lin, ln)| {
            h.apply(lin).apply(ln).gelu("none")
        });
        h.apply(&self.out)
    }
}

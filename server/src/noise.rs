//! Seeded latent noise generated on the host, so an action depends only on its seed and
//! never on the global libtorch generator (which other threads may advance).

use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};
use rand_distr::StandardNormal;
use tch::Tensor;

/// `n` standard-normal values from `rng` as a 1-D CPU tensor.
pub fn gaussian(rng: &mut impl Rng, n: usize) -> Tensor {
    let v: Vec<f32> = (0..n).map(|_| rng.sample(StandardNormal)).collect();
    Tensor::from_slice(&v)
}

/// Standard-normal values from `rng` shaped `shape`, on `device`.
pub fn gaussian_shaped(rng: &mut impl Rng, shape: &[i64], device: tch::Device) -> Tensor {
    let n = shape.iter().product::<i64>().max(0) as usize;
    gaussian(rng, n).view(shape).to_device(device)
}

/// `n` standard-normal values that are a pure function of `seed`.
pub fn gaussian_values(seed: u64, n: usize) -> Vec<f32> {
    let mut rng = StdRng::seed_from_u64(seed);
    (0..n).map(|_| rng.sample(StandardNormal)).collect()
}

/// `n` values uniform in [0, 1) as a 1-D CPU tensor.
pub fn uniform(rng: &mut impl Rng, n: usize) -> Tensor {
    let v: Vec<f32> = (0..n).map(|_| rng.random::<f32>()).collect();
    Tensor::from_slice(&v)
}

/// `n` integers uniform in `0..high` as a 1-D CPU `Int64` tensor.
pub fn indices(rng: &mut impl Rng, n: usize, high: i64) -> Tensor {
    let v: Vec<i64> = (0..n).map(|_| rng.random_range(0..high.max(1))).collect();
    Tensor::from_slice(&v)
}

/// Serialises network initialisation: libtorch's initialisers draw from one global
/// generator, so two agents built at once on different threads would interleave draws.
pub static INIT_LOCK: std::sync::Mutex<()> = std::sync::Mutex::new(());

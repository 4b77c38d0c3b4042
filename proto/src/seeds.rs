//! Seeds shared by every loop that evaluates a policy (`dice demo` in the server,
//! `dice finetune` in the client driver), so both score the same episodes.

/// Evaluation episode `i` uses env seed `EVAL_SEED_BASE + i`, far from training seeds.
pub const EVAL_SEED_BASE: u64 = 1_000_000;

/// Mixes two numbers into a seed (the SplitMix64 finaliser).
pub fn seed_for(a: u64, b: u64) -> u64 {
    let mut z = a ^ b.wrapping_mul(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

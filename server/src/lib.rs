//! dice-server: the DICE-RL engine (frozen generative prior, residual actor, critic
//! ensemble, replay, learner, best-of-N acting) and the `dice` binary.

pub mod envs;
pub mod replay;

//! dice-server: the DICE-RL engine (frozen generative prior, residual actor, critic
//! ensemble, replay, learner, best-of-N acting) and the `dice` binary.
//!
//! Module map: `nets` (networks), `prior` (generative priors and their pretraining),
//! `replay` (episode staging, chunk transitions, RLPD mixing), `agent` (the DICE-RL
//! equations, learner, acting, checkpoints), `envs` (the built-in task), `train` (the
//! in-process finetuning loop and evaluation), `bench` (`dice bench`).

pub mod agent;
pub mod bench;
pub mod config;
pub mod device;
pub mod envs;
pub mod error;
pub mod host;
pub mod nets;
pub mod noise;
pub mod optim;
pub mod prior;
pub mod replay;
pub mod schedule;
pub mod service;
pub mod train;

pub use agent::Agent;
pub use config::Config;
pub use error::{DiceError, Result};

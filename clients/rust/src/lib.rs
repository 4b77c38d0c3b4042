//! Typed async client for the dice-rl gRPC service.
//!
//! - [`AgentClient`]: the Agent service (create, upload demos, pretrain, act, push, train,
//!   checkpoints, stats), with replies decoded and checked against `agent.proto`.
//! - [`RemoteEnv`]: a Gymnasium-compatible Env service, replies checked against its spec.
//! - [`pb`], [`tensor`], [`demos`]: the wire contract, re-exported from `dice-proto`.
//! - [`driver`]: the training loop behind `dice finetune --env-endpoint ADDR ...`.
//! - [`ServiceProcess`]: a local `dice serve` / `dice serve-env` process and its address.

#![warn(missing_docs)]

pub use dice_proto::{demos, pb, tensor};

pub mod act;
pub mod client;
pub mod driver;
pub mod env;
pub mod error;
pub mod process;
pub mod transitions;

pub use act::{act_request, ActOutcome};
pub use client::{AgentClient, AuthChannel, Bearer, ConnectOptions, TlsOptions};
pub use driver::{run_finetune, FinetuneOptions, FinetuneReport};
pub use env::{EnvSpecInfo, RemoteEnv, StepOutcome};
pub use error::ClientError;
pub use process::{ServiceProcess, SpawnError};
pub use transitions::{image_map, Camera, Transitions};

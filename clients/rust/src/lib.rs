//! Typed async client for the dice-rl gRPC service.
//!
//! - [`AgentClient`]: the Agent service (create, upload demos, pretrain, act, push, train,
//!   checkpoints, stats), with replies decoded and checked against `agent.proto`.
//! - [`RemoteEnv`]: a Gymnasium-compatible Env service, replies checked against its spec.
//! - [`tensor`]: building and reading the wire [`pb::Tensor`].
//! - [`demos`]: demonstration files of length-delimited `Episode` messages.
//! - [`driver`]: the training loop behind `dice finetune --env-endpoint ADDR ...`.

#![warn(missing_docs)]

/// Generated protobuf and gRPC code for `dice.v1`.
#[allow(missing_docs, clippy::all)]
pub mod pb {
    tonic::include_proto!("dice.v1");

    /// Encoded file descriptor set of `dice.v1`, for gRPC reflection.
    pub const FILE_DESCRIPTOR_SET: &[u8] =
        tonic::include_file_descriptor_set!("dice_v1_descriptor");
}

pub mod act;
pub mod client;
pub mod demos;
pub mod driver;
pub mod env;
pub mod error;
pub mod tensor;
pub mod transitions;

pub use act::{act_request, ActOutcome};
pub use client::{AgentClient, AuthChannel, Bearer, ConnectOptions, TlsOptions};
pub use driver::{run_finetune, FinetuneOptions, FinetuneReport};
pub use env::{EnvSpecInfo, RemoteEnv, StepOutcome};
pub use error::ClientError;
pub use transitions::Transitions;

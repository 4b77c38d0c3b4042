//! The dice-rl wire contract, shared by the server (`dice-server`) and the clients
//! (`dice-client`), so neither depends on the other:
//!
//! - [`pb`]: generated protobuf messages and gRPC stubs of `proto/dice/v1/*.proto`, and the
//!   encoded file descriptor set the server's reflection publishes.
//! - [`tensor`]: building and reading the wire [`pb::Tensor`].
//! - [`demos`]: demonstration files of length-delimited `Episode` messages.
//! - [`seeds`]: the seed mixing both the server's in-process loop and the client driver use,
//!   so their evaluation episodes start from the same states.

#![warn(missing_docs)]

/// Generated protobuf and gRPC code for `dice.v1`.
#[allow(missing_docs, clippy::all)]
pub mod pb {
    tonic::include_proto!("dice.v1");

    /// Encoded file descriptor set of `dice.v1`, for gRPC reflection.
    pub const FILE_DESCRIPTOR_SET: &[u8] =
        tonic::include_file_descriptor_set!("dice_v1_descriptor");
}

pub mod demos;
pub mod seeds;
pub mod tensor;

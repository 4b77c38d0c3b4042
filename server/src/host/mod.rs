//! Hosting agents, apart from any transport: the registry of agents, each agent's engine
//! behind a fair lock with its published view, the act batcher, the background learner,
//! per-agent quotas, statistics, and durability (write-ahead log and snapshots).
//!
//! Nothing here knows tonic or gRPC status codes: operations return [`crate::DiceError`],
//! which the gRPC layer (`service`) maps onto codes. The write-ahead log stores encoded
//! requests as opaque records; decoding them on replay is the conversion side's, handed
//! in as a [`durable::ApplyRecord`].

pub mod batcher;
pub mod durable;
pub mod handle;
mod learner;
pub mod quota;
pub mod registry;
pub mod stats;
pub mod wal;

//! `dice bench serve` and `dice bench load`: the service measured from the outside, over
//! loopback gRPC with the real client (the engine's own benchmarks are
//! `dice_server::bench`).

pub mod load;
pub mod serve;

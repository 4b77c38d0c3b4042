//! Bakes the libtorch folder into the `dice` binary (see `server/libtorch_link.rs`).

include!("../server/libtorch_link.rs");

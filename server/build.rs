//! Bakes the libtorch folder into the engine's test binaries (see `libtorch_link.rs`).

include!("libtorch_link.rs");

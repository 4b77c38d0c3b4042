// The build script of every package whose binaries link libtorch (`include!`d by
// `server/build.rs` and `cli/build.rs`): bakes the libtorch location into the binaries so
// users never export `LD_LIBRARY_PATH`, and links `libtorch_cuda` eagerly when the libtorch
// in use ships it (the linker would otherwise drop it as unused and CUDA would never
// register). The package must depend on `torch-sys` directly to see `DEP_TCH_LIBTORCH_LIB`.

use std::path::PathBuf;

fn main() {
    println!("cargo:rerun-if-env-changed=DEP_TCH_LIBTORCH_LIB");
    // `torch-sys` (links = "tch") reports the folder it linked against.
    let Some(lib) = std::env::var_os("DEP_TCH_LIBTORCH_LIB").map(PathBuf::from) else {
        println!("cargo:warning=torch-sys did not report its libtorch folder; no rpath baked");
        return;
    };
    println!("cargo:rustc-link-arg=-Wl,-rpath,{}", lib.display());
    if lib.join("libtorch_cuda.so").exists() {
        println!("cargo:rustc-link-arg=-Wl,--no-as-needed");
        println!("cargo:rustc-link-arg=-ltorch_cuda");
        println!("cargo:rustc-link-arg=-Wl,--as-needed");
    }
}

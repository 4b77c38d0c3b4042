//! Shared by the integration tests: the `dice` binary, scratch folders and spawned
//! services that print `listening on ADDR`.
#![allow(dead_code)]

use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::Duration;

/// The `dice` binary, or a panic that says how to build it.
pub fn dice_bin() -> PathBuf {
    let workspace = Path::new(env!("CARGO_MANIFEST_DIR")).join("../..");
    let bin = std::env::var_os("DICE_BIN")
        .map(PathBuf::from)
        .unwrap_or_else(|| {
            // A relative CARGO_TARGET_DIR is relative to the workspace root, where cargo ran.
            let target = std::env::var_os("CARGO_TARGET_DIR")
                .map(|d| workspace.join(d))
                .unwrap_or_else(|| workspace.join("target"));
            target.join("release/dice")
        });
    assert!(
        bin.is_file(),
        "the dice binary is missing at {}: build it with `cargo build --release -p dice-server` \
         (or point DICE_BIN at it)",
        bin.display()
    );
    bin
}

/// A scratch directory for one test, removed on drop.
pub struct Scratch(pub PathBuf);

impl Scratch {
    pub fn new(name: &str) -> Self {
        let dir =
            std::env::temp_dir().join(format!("dice-client-it-{}-{name}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).expect("create scratch dir");
        Self(dir)
    }
}

impl Drop for Scratch {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

/// A running `dice` service, killed on drop.
pub type Service = dice_client::ServiceProcess;

/// Starts `dice <args>` and waits for its `listening on ADDR` line; stderr goes to `log`.
pub fn spawn_service(args: &[&str], log: &Path) -> Service {
    let stderr = std::fs::File::create(log).expect("create log file");
    let mut cmd = Command::new(dice_bin());
    cmd.args(args).stderr(stderr);
    Service::spawn(cmd, Duration::from_secs(120)).unwrap_or_else(|e| {
        panic!(
            "dice {args:?}: {e}; its log {}:\n{}",
            log.display(),
            std::fs::read_to_string(log).unwrap_or_default()
        )
    })
}

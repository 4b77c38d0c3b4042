//! Shared by the integration tests: the `dice` binary, scratch folders and spawned
//! services that print `listening on ADDR`.
#![allow(dead_code)]

use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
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
pub struct Service {
    pub child: Child,
    pub addr: String,
}

impl Drop for Service {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// Starts `dice <args>` and waits for its `listening on ADDR` line; stderr goes to `log`.
pub fn spawn_service(args: &[&str], log: &Path) -> Service {
    let stderr = std::fs::File::create(log).expect("create log file");
    let mut child = Command::new(dice_bin())
        .args(args)
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(stderr)
        .spawn()
        .unwrap_or_else(|e| panic!("spawning dice {args:?}: {e}"));
    let stdout = child.stdout.take().expect("piped stdout");
    let (tx, rx) = std::sync::mpsc::channel();
    std::thread::spawn(move || {
        let mut lines = BufReader::new(stdout).lines();
        let _ = tx.send(lines.next());
        // Keep draining so the service never blocks on a full pipe.
        for _ in lines {}
    });
    let mut service = Service {
        child,
        addr: String::new(),
    };
    let line = match rx.recv_timeout(Duration::from_secs(120)) {
        Ok(Some(Ok(line))) => line,
        other => panic!(
            "dice {args:?} printed no `listening on` line ({other:?}); its log {}:\n{}",
            log.display(),
            std::fs::read_to_string(log).unwrap_or_default()
        ),
    };
    service.addr = line
        .strip_prefix("listening on ")
        .unwrap_or_else(|| panic!("dice {args:?}: expected `listening on ADDR`, got {line:?}"))
        .trim()
        .to_string();
    service
}

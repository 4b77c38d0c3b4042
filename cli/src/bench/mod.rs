//! `dice bench serve` and `dice bench load`: the service measured from the outside, over
//! loopback gRPC with the real client (the engine's own benchmarks are
//! `dice_server::bench`).

pub mod load;
pub mod serve;

use anyhow::{Context, Result};
use dice_client::ServiceProcess;
use std::path::PathBuf;
use std::process::Command;
use std::time::Duration;

/// A `dice serve` started by a bench from this binary: loopback, a scratch data folder,
/// `/metrics` on; killed and its folder removed on drop.
pub struct LocalServer {
    /// The process and its address.
    pub process: ServiceProcess,
    /// `HOST:PORT` of its `--metrics-addr`.
    pub metrics_addr: String,
    dir: PathBuf,
}

impl LocalServer {
    /// Starts it with `threads` libtorch threads; its log goes to `serve.log` beside the
    /// data folder (shown in the error when it does not start).
    pub fn start(threads: usize) -> Result<Self> {
        let dir = std::env::temp_dir().join(format!("dice-bench-{}", std::process::id()));
        std::fs::create_dir_all(&dir).with_context(|| format!("creating {}", dir.display()))?;
        let log_path = dir.join("serve.log");
        let log = std::fs::File::create(&log_path)
            .with_context(|| format!("creating {}", log_path.display()))?;
        let mut cmd = Command::new(std::env::current_exe().context("this binary's path")?);
        cmd.args([
            "--threads",
            &threads.to_string(),
            "serve",
            "--addr",
            "127.0.0.1:0",
        ])
        .arg("--data-dir")
        .arg(dir.join("data"))
        .args(["--metrics-addr", "127.0.0.1:0"])
        .stderr(log);
        let failed = |e: &dyn std::fmt::Display| {
            let tail = std::fs::read_to_string(&log_path).unwrap_or_default();
            anyhow::anyhow!("starting dice serve: {e}; its log:\n{tail}")
        };
        let process =
            ServiceProcess::spawn(cmd, Duration::from_secs(120)).map_err(|e| failed(&e))?;
        let line = process
            .next_line(Duration::from_secs(30))
            .unwrap_or_default();
        let metrics_addr = line
            .strip_prefix("metrics on http://")
            .and_then(|rest| rest.split('/').next())
            .filter(|a| !a.is_empty())
            .ok_or_else(|| {
                failed(&format!(
                    "expected `metrics on http://HOST:PORT/...`, got {line:?}"
                ))
            })?
            .to_string();
        Ok(Self {
            process,
            metrics_addr,
            dir,
        })
    }
}

impl Drop for LocalServer {
    fn drop(&mut self) {
        let _ = self.process.kill();
        let _ = std::fs::remove_dir_all(&self.dir);
    }
}

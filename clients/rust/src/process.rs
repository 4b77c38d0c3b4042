//! A local `dice` service process: started, its address read, killed on drop.
//!
//! `dice serve` and `dice serve-env` print exactly one line, `listening on HOST:PORT`, on
//! stdout once they accept connections (with `--metrics-addr`, `dice serve` prints a
//! `metrics on http://HOST:PORT/metrics` line after it). [`ServiceProcess::spawn`] starts
//! such a command, waits for that line and keeps draining stdout so the service never
//! blocks on a full pipe; later lines stay readable with [`ServiceProcess::next_line`].
//!
//! ```no_run
//! use std::process::Command;
//! use std::time::Duration;
//! use dice_client::ServiceProcess;
//!
//! let mut cmd = Command::new("dice");
//! cmd.args(["serve", "--addr", "127.0.0.1:0", "--data-dir", "/tmp/dice-data"]);
//! let server = ServiceProcess::spawn(cmd, Duration::from_secs(60))?;
//! println!("agent service at {}", server.endpoint());
//! # Ok::<(), dice_client::SpawnError>(())
//! ```

use std::io::{BufRead, BufReader};
use std::process::{Child, Command, ExitStatus, Stdio};
use std::sync::mpsc::{self, Receiver, RecvTimeoutError};
use std::time::Duration;

/// The line prefix a `dice` service prints once it is listening.
pub const LISTENING_PREFIX: &str = "listening on ";

/// Why a service process could not be started.
#[derive(Debug, thiserror::Error)]
pub enum SpawnError {
    /// The program could not be executed at all.
    #[error("cannot start {program}: {source}")]
    Start {
        /// The program as given to the command.
        program: String,
        /// The operating system's error.
        source: std::io::Error,
    },
    /// The process closed stdout (or exited) before printing its address.
    #[error("{program} exited before printing `{LISTENING_PREFIX}HOST:PORT` ({status})")]
    Exited {
        /// The program.
        program: String,
        /// How it ended, when known.
        status: String,
    },
    /// No line came within the timeout; the process has been killed.
    #[error("{program} printed no `{LISTENING_PREFIX}HOST:PORT` line within {timeout:?}")]
    Timeout {
        /// The program.
        program: String,
        /// How long it was given.
        timeout: Duration,
    },
    /// The first line was something else; the process has been killed.
    #[error("{program}: expected `{LISTENING_PREFIX}HOST:PORT` as the first line, got {line:?}")]
    UnexpectedLine {
        /// The program.
        program: String,
        /// The line it printed.
        line: String,
    },
}

/// A running `dice` service; killed and reaped on drop unless already waited for.
#[derive(Debug)]
pub struct ServiceProcess {
    child: Child,
    addr: String,
    lines: Receiver<String>,
}

impl ServiceProcess {
    /// Starts `cmd` (stdout is taken over, stdin closed; stderr and everything else are
    /// the caller's) and waits up to `timeout` for its `listening on HOST:PORT` line.
    ///
    /// # Errors
    /// [`SpawnError`] when the program cannot start, exits first, is silent for `timeout`
    /// or prints another first line; the process is killed in the last two cases.
    pub fn spawn(mut cmd: Command, timeout: Duration) -> Result<Self, SpawnError> {
        let program = cmd.get_program().to_string_lossy().into_owned();
        let mut child = cmd
            .stdin(Stdio::null())
            .stdout(Stdio::piped())
            .spawn()
            .map_err(|source| SpawnError::Start {
                program: program.clone(),
                source,
            })?;
        let stdout = child.stdout.take().ok_or_else(|| SpawnError::Exited {
            program: program.clone(),
            status: "no stdout pipe".into(),
        })?;
        let (tx, lines) = mpsc::channel();
        std::thread::spawn(move || {
            for line in BufReader::new(stdout).lines() {
                let Ok(line) = line else { break };
                // Keep reading after the receiver is gone: the pipe must never fill up.
                let _ = tx.send(line);
            }
        });
        let mut service = Self {
            child,
            addr: String::new(),
            lines,
        };
        let first = match service.lines.recv_timeout(timeout) {
            Ok(line) => line,
            Err(RecvTimeoutError::Timeout) => return Err(SpawnError::Timeout { program, timeout }),
            Err(RecvTimeoutError::Disconnected) => {
                let status = match service.child.wait() {
                    Ok(status) => status.to_string(),
                    Err(e) => format!("wait failed: {e}"),
                };
                return Err(SpawnError::Exited { program, status });
            }
        };
        match first.trim().strip_prefix(LISTENING_PREFIX) {
            Some(addr) if !addr.is_empty() => service.addr = addr.to_string(),
            _ => {
                return Err(SpawnError::UnexpectedLine {
                    program,
                    line: first,
                })
            }
        }
        Ok(service)
    }

    /// `HOST:PORT` as the service printed it.
    pub fn addr(&self) -> &str {
        &self.addr
    }

    /// `http://HOST:PORT`, for clients that want a URI.
    pub fn endpoint(&self) -> String {
        format!("http://{}", self.addr)
    }

    /// The process id.
    pub fn id(&self) -> u32 {
        self.child.id()
    }

    /// The next stdout line after the address line, waiting up to `timeout`; `None` when
    /// none came or stdout is closed.
    pub fn next_line(&self, timeout: Duration) -> Option<String> {
        self.lines.recv_timeout(timeout).ok()
    }

    /// Waits for the process to exit (after a signal sent by the caller, say).
    ///
    /// # Errors
    /// The operating system's error from `wait`.
    pub fn wait(&mut self) -> std::io::Result<ExitStatus> {
        self.child.wait()
    }

    /// Kills the process (if it still runs) and waits for it.
    ///
    /// # Errors
    /// The operating system's error from `kill` or `wait`.
    pub fn kill(&mut self) -> std::io::Result<ExitStatus> {
        if self.child.try_wait()?.is_none() {
            self.child.kill()?;
        }
        self.child.wait()
    }

    /// Whether the process has exited, without blocking.
    ///
    /// # Errors
    /// The operating system's error from `try_wait`.
    pub fn try_wait(&mut self) -> std::io::Result<Option<ExitStatus>> {
        self.child.try_wait()
    }
}

impl Drop for ServiceProcess {
    fn drop(&mut self) {
        let _ = self.kill();
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sh(script: &str) -> Command {
        let mut cmd = Command::new("sh");
        cmd.args(["-c", script]);
        cmd
    }

    #[test]
    fn reads_the_address_and_later_lines() {
        let s = ServiceProcess::spawn(
            sh("echo 'listening on 127.0.0.1:4242'; echo 'metrics on x'; sleep 30"),
            Duration::from_secs(10),
        )
        .expect("spawns");
        assert_eq!(s.addr(), "127.0.0.1:4242");
        assert_eq!(s.endpoint(), "http://127.0.0.1:4242");
        assert_eq!(
            s.next_line(Duration::from_secs(10)).as_deref(),
            Some("metrics on x")
        );
        assert_eq!(s.next_line(Duration::from_millis(50)), None);
    }

    #[test]
    fn names_what_went_wrong() {
        let err = ServiceProcess::spawn(sh("echo hello; sleep 30"), Duration::from_secs(10))
            .expect_err("another first line");
        assert!(
            matches!(&err, SpawnError::UnexpectedLine { line, .. } if line == "hello"),
            "{err}"
        );
        let err =
            ServiceProcess::spawn(sh("exit 3"), Duration::from_secs(10)).expect_err("exits first");
        assert!(err.to_string().contains("exited before printing"), "{err}");
        assert!(err.to_string().contains('3'), "{err}");
        let err =
            ServiceProcess::spawn(sh("sleep 30"), Duration::from_millis(200)).expect_err("silent");
        assert!(matches!(err, SpawnError::Timeout { .. }), "{err}");
        let err = ServiceProcess::spawn(Command::new("/nonexistent/dice"), Duration::from_secs(1))
            .expect_err("no such program");
        assert!(err.to_string().contains("/nonexistent/dice"), "{err}");
    }
}

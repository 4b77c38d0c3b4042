//! Durable agents: every acknowledged push and demo upload is in the agent's write-ahead
//! log before the reply, snapshots hold everything else, and `dice serve --resume DIR`
//! rebuilds each agent from its newest readable snapshot plus the log after it.
//!
//! ```text
//! DIR/durable/<agent id>/agent.json             id, config, background training
//!                       /wal/<lsn>.wal          log segments (see `wal`)
//!                       /snapshots/<lsn>/       a checkpoint (models, optimisers, replay,
//!                                               counters) + staging.bin (open episodes)
//!                                               + state.json (push sessions, lsn), last
//! ```
//! A snapshot named `<lsn>` covers log records below `lsn`; recovery replays the rest
//! through the same validation and ingestion code as the live RPCs. Snapshots are written
//! to a temporary folder and renamed, so a visible one is complete; the newest that fails
//! its checks is reported (naming the file) and the next older one is used instead.

use super::handle::{AgentHandle, PushSession};
use super::wal::{dir_entries, Wal, WalOptions};
use crate::agent::Agent;
use crate::config::Config;
use crate::error::{DiceError, Result};
use dice_proto::pb;
use prost::Message;
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::time::Instant;

/// When appended log records reach the disk.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum FsyncPolicy {
    /// fsync before every acknowledgement: survives power loss.
    Always,
    /// fsync every `fsync_interval_ms` from a background task: a power cut can lose that
    /// window; a crashed or killed process loses nothing (the data is in the page cache).
    Interval,
    /// Never fsync: survives process crashes, not power loss.
    Never,
}

/// `[durability]`.
#[derive(Debug, Clone, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct DurabilitySettings {
    /// Log every acknowledged push and demo upload and take snapshots.
    pub enabled: bool,
    /// When log writes reach the disk.
    pub fsync: FsyncPolicy,
    /// Period of the `interval` policy.
    pub fsync_interval_ms: u64,
    /// A log segment is closed and a new one started past this size.
    pub segment_bytes: u64,
    /// Seconds between snapshots of an agent with new data (0: only at shutdown).
    pub snapshot_every_s: u64,
    /// Snapshots kept per agent (the log is kept back to the oldest).
    pub keep_snapshots: usize,
}

impl Default for DurabilitySettings {
    fn default() -> Self {
        Self {
            enabled: false,
            fsync: FsyncPolicy::Always,
            fsync_interval_ms: 100,
            segment_bytes: 64 << 20,
            snapshot_every_s: 300,
            keep_snapshots: 2,
        }
    }
}

/// Log record: an `UploadDemos` call, as length-delimited `dice.v1.Episode` messages.
pub const KIND_DEMOS: u8 = 1;
/// Log record: one `PushTransitionsRequest`, encoded.
pub const KIND_PUSH: u8 = 2;

/// `state.json` version: 2 keeps each push session's first and last seq_no (version 1
/// kept the last only, and still loads).
const STATE_VERSION: u32 = 2;

/// `agent.json`.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct AgentMeta {
    /// Agent id.
    pub id: String,
    /// The config it was created with, as TOML.
    pub config: String,
    /// Background training on.
    pub background: bool,
}

/// `state.json` of a snapshot: what the checkpoint does not hold.
#[derive(Debug, Clone, Serialize, Deserialize)]
struct SnapshotState {
    version: u32,
    /// Records below this lsn are in the snapshot.
    lsn: u64,
    /// Stored seq_nos per push session.
    sessions: BTreeMap<String, PushSession>,
    pushed_steps: u64,
    duplicate_pushes: u64,
    /// CRC-32 and size of staging.bin.
    staging_crc32: u32,
    staging_bytes: u64,
}

/// The durable side of one agent.
#[derive(Debug)]
pub struct Journal {
    dir: PathBuf,
    wal: Wal,
    settings: DurabilitySettings,
    snap_lsn: Option<u64>,
    snap_grad_steps: u64,
    snap_at: Instant,
}

/// Where an agent's durable files live.
pub fn agent_dir(root: &Path, id: &str) -> PathBuf {
    root.join("durable").join(id)
}

fn wal_options(s: &DurabilitySettings) -> WalOptions {
    WalOptions {
        fsync: s.fsync,
        segment_bytes: s.segment_bytes,
    }
}

fn write_atomic(path: &Path, bytes: &[u8], fsync: bool) -> Result<()> {
    let tmp = path.with_extension("tmp");
    std::fs::write(&tmp, bytes).map_err(|e| DiceError::io(&tmp, e))?;
    if fsync {
        sync_file(&tmp)?;
    }
    std::fs::rename(&tmp, path).map_err(|e| DiceError::io(path, e))
}

fn sync_file(path: &Path) -> Result<()> {
    std::fs::File::open(path)
        .and_then(|f| f.sync_all())
        .map_err(|e| DiceError::io(path, e))
}

fn corrupt(path: &Path, reason: impl std::fmt::Display) -> DiceError {
    DiceError::Corrupt {
        path: path.display().to_string(),
        reason: reason.to_string(),
    }
}

impl Journal {
    /// Starts the durable files of a new agent (an existing folder of that id is replaced).
    pub fn create(root: &Path, meta: &AgentMeta, settings: &DurabilitySettings) -> Result<Self> {
        let dir = agent_dir(root, &meta.id);
        if dir.exists() {
            std::fs::remove_dir_all(&dir).map_err(|e| DiceError::io(&dir, e))?;
        }
        std::fs::create_dir_all(dir.join("snapshots")).map_err(|e| DiceError::io(&dir, e))?;
        let journal = Self::open(dir, 0, None, 0, settings, &mut |_, _, _| Ok(()))?.0;
        journal.write_meta(meta)?;
        Ok(journal)
    }

    fn open(
        dir: PathBuf,
        from: u64,
        snap_lsn: Option<u64>,
        snap_grad_steps: u64,
        settings: &DurabilitySettings,
        apply: &mut super::wal::RecordFn<'_>,
    ) -> Result<(Self, super::wal::Recovered)> {
        let (wal, rec) = Wal::recover(&dir.join("wal"), from, wal_options(settings), apply)?;
        Ok((
            Self {
                dir,
                wal,
                settings: settings.clone(),
                snap_lsn,
                snap_grad_steps,
                snap_at: Instant::now(),
            },
            rec,
        ))
    }

    /// Rewrites `agent.json`.
    pub fn write_meta(&self, meta: &AgentMeta) -> Result<()> {
        let text = serde_json::to_vec_pretty(meta).expect("agent meta serialises. This is a bug.");
        write_atomic(
            &self.dir.join("agent.json"),
            &text,
            self.settings.fsync != FsyncPolicy::Never,
        )
    }

    /// Appends one record (on disk before this returns under `fsync = always`).
    pub fn append(&mut self, kind: u8, payload: &[u8]) -> Result<u64> {
        self.wal.append(kind, payload)
    }

    /// Flushes the log (the `interval` policy's tick).
    pub fn sync(&mut self) -> Result<()> {
        self.wal.sync()
    }

    /// Whether a periodic snapshot is due: the period passed and something changed.
    pub fn snapshot_due(&self, grad_steps: u64) -> bool {
        let every = self.settings.snapshot_every_s;
        every > 0 && self.snap_at.elapsed().as_secs() >= every && self.dirty(grad_steps)
    }

    /// Whether anything changed since the last snapshot.
    pub fn dirty(&self, grad_steps: u64) -> bool {
        self.snap_lsn != Some(self.wal.next_lsn()) || self.snap_grad_steps != grad_steps
    }

    /// Writes a snapshot of `agent` (caller holds the engine lock, so the log cannot move)
    /// and prunes old snapshots and the log segments only they needed.
    pub fn snapshot(
        &mut self,
        agent: &Agent,
        sessions: &std::collections::HashMap<String, PushSession>,
        pushed_steps: u64,
        duplicate_pushes: u64,
    ) -> Result<PathBuf> {
        let fsync = self.settings.fsync != FsyncPolicy::Never;
        self.wal.sync()?;
        let lsn = self.wal.next_lsn();
        let snaps = self.dir.join("snapshots");
        let tmp = snaps.join(format!(".tmp-{lsn}"));
        if tmp.exists() {
            std::fs::remove_dir_all(&tmp).map_err(|e| DiceError::io(&tmp, e))?;
        }
        agent.save(&tmp)?;
        let mut staging = Vec::new();
        agent.write_staging(&mut staging)?;
        std::fs::write(tmp.join("staging.bin"), &staging)
            .map_err(|e| DiceError::io(tmp.join("staging.bin"), e))?;
        let state = SnapshotState {
            version: STATE_VERSION,
            lsn,
            sessions: sessions.iter().map(|(k, v)| (k.clone(), *v)).collect(),
            pushed_steps,
            duplicate_pushes,
            staging_crc32: crc32fast::hash(&staging),
            staging_bytes: staging.len() as u64,
        };
        let text = serde_json::to_vec(&state).expect("snapshot state serialises. This is a bug.");
        std::fs::write(tmp.join("state.json"), text)
            .map_err(|e| DiceError::io(tmp.join("state.json"), e))?;
        if fsync {
            for entry in std::fs::read_dir(&tmp).map_err(|e| DiceError::io(&tmp, e))? {
                sync_file(&entry.map_err(|e| DiceError::io(&tmp, e))?.path())?;
            }
            sync_file(&tmp)?;
        }
        let dst = snaps.join(format!("{lsn:020}"));
        if dst.exists() {
            // Same log position, newer training state: replace it.
            std::fs::remove_dir_all(&dst).map_err(|e| DiceError::io(&dst, e))?;
        }
        std::fs::rename(&tmp, &dst).map_err(|e| DiceError::io(&dst, e))?;
        if fsync {
            sync_file(&snaps)?;
        }
        self.snap_lsn = Some(lsn);
        self.snap_grad_steps = agent.counters.grad_steps;
        self.snap_at = Instant::now();
        let kept = list_snapshots(&self.dir)?;
        let keep = self.settings.keep_snapshots.max(1);
        for (_, old) in kept.iter().skip(keep) {
            std::fs::remove_dir_all(old).map_err(|e| DiceError::io(old, e))?;
        }
        if let Some((oldest, _)) = kept.iter().take(keep).next_back() {
            self.wal.prune_before(*oldest)?;
        }
        Ok(dst)
    }
}

/// Snapshots of an agent folder, newest first.
fn list_snapshots(dir: &Path) -> Result<Vec<(u64, PathBuf)>> {
    let mut out: Vec<(u64, PathBuf)> = dir_entries(&dir.join("snapshots"))?
        .into_iter()
        .filter_map(|(name, path)| Some((name.parse().ok()?, path)))
        .collect();
    out.sort_by(|a, b| b.cmp(a));
    Ok(out)
}

/// One snapshot read back and checked.
struct LoadedSnapshot {
    agent: Agent,
    state: SnapshotState,
}

fn load_snapshot(dir: &Path, device: tch::Device) -> Result<LoadedSnapshot> {
    let state_path = dir.join("state.json");
    let text = std::fs::read(&state_path).map_err(|e| DiceError::io(&state_path, e))?;
    let state: SnapshotState =
        serde_json::from_slice(&text).map_err(|e| corrupt(&state_path, e))?;
    if state.version > STATE_VERSION {
        return Err(corrupt(
            &state_path,
            format!(
                "state version {} is newer than {STATE_VERSION}",
                state.version
            ),
        ));
    }
    let staging_path = dir.join("staging.bin");
    let staging = std::fs::read(&staging_path).map_err(|e| DiceError::io(&staging_path, e))?;
    if staging.len() as u64 != state.staging_bytes
        || crc32fast::hash(&staging) != state.staging_crc32
    {
        return Err(corrupt(
            &staging_path,
            format!(
                "expected {} bytes with CRC-32 {:08x}, found {} bytes with {:08x}",
                state.staging_bytes,
                state.staging_crc32,
                staging.len(),
                crc32fast::hash(&staging)
            ),
        ));
    }
    let mut agent = Agent::load(dir, device)?;
    agent
        .read_staging(&mut staging.as_slice())
        .map_err(|e| corrupt(&staging_path, e))?;
    Ok(LoadedSnapshot { agent, state })
}

/// What resuming one agent did (printed by `dice serve --resume`).
#[derive(Debug, Clone)]
pub struct AgentRecovery {
    /// Agent id.
    pub id: String,
    /// The snapshot used, if any.
    pub snapshot: Option<PathBuf>,
    /// Newer snapshots that failed their checks, with the error naming the file.
    pub skipped_snapshots: Vec<String>,
    /// Log records replayed after the snapshot.
    pub replayed: u64,
    /// Log damage found (and repaired by truncation), naming the file.
    pub damage: Option<String>,
}

impl std::fmt::Display for AgentRecovery {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "agent {:?}: ", self.id)?;
        match &self.snapshot {
            Some(s) => write!(f, "snapshot {}", s.display())?,
            None => write!(f, "no snapshot")?,
        }
        write!(f, " + {} log records", self.replayed)?;
        for s in &self.skipped_snapshots {
            write!(f, "; skipped damaged snapshot: {s}")?;
        }
        if let Some(d) = &self.damage {
            write!(f, "; log damage: {d}")?;
        }
        Ok(())
    }
}

/// The agent folders under `root/durable`.
pub fn agent_dirs(root: &Path) -> Result<Vec<PathBuf>> {
    let mut out: Vec<PathBuf> = dir_entries(&root.join("durable"))?
        .into_iter()
        .map(|(_, path)| path)
        .filter(|path| path.join("agent.json").exists())
        .collect();
    out.sort();
    Ok(out)
}

/// Reads `agent.json`.
pub fn read_meta(dir: &Path) -> Result<AgentMeta> {
    let path = dir.join("agent.json");
    let text = std::fs::read(&path).map_err(|e| DiceError::io(&path, e))?;
    serde_json::from_slice(&text).map_err(|e| corrupt(&path, e))
}

/// What a folder resumes to, before its log is replayed.
pub struct Restored {
    /// The agent: from the newest readable snapshot (ready), or fresh from `agent.json`.
    pub agent: Agent,
    /// The snapshot used and its lsn.
    pub snapshot: Option<(PathBuf, u64)>,
    /// Newer snapshots that failed their checks (moved aside), with the error.
    pub skipped: Vec<String>,
    /// Push de-duplication state of the snapshot.
    pub sessions: Option<RestoredSessions>,
}

/// The agent a folder resumes to: its newest readable snapshot (ready) or, with none, a
/// fresh agent from `agent.json`'s config (demos come back from the log).
pub fn restore_agent(dir: &Path, meta: &AgentMeta, device: tch::Device) -> Result<Restored> {
    let snaps = list_snapshots(dir)?;
    let mut skipped = Vec::new();
    for (lsn, path) in &snaps {
        match load_snapshot(path, device) {
            Ok(s) => {
                let sessions = RestoredSessions {
                    sessions: s.state.sessions.into_iter().collect(),
                    pushed_steps: s.state.pushed_steps,
                    duplicate_pushes: s.state.duplicate_pushes,
                };
                return Ok(Restored {
                    agent: s.agent,
                    snapshot: Some((path.clone(), *lsn)),
                    skipped,
                    sessions: Some(sessions),
                });
            }
            Err(e) => {
                // Moved aside, so it is neither tried again nor counted as a kept snapshot.
                let aside = path.with_extension("damaged");
                tracing::error!(
                    "skipping damaged snapshot {} (moved to {}): {e}",
                    path.display(),
                    aside.display()
                );
                std::fs::rename(path, &aside).map_err(|e| DiceError::io(path, e))?;
                skipped.push(e.to_string());
            }
        }
    }
    if !snaps.is_empty() {
        return Err(corrupt(
            &dir.join("snapshots"),
            format!("no snapshot is readable: {}", skipped.join("; ")),
        ));
    }
    let cfg = Config::from_toml(&meta.config)?;
    let norm = crate::agent::normalize::Normalizer::identity(cfg.task.obs_dim, cfg.task.act_dim);
    Ok(Restored {
        agent: Agent::new(cfg, device, norm)?,
        snapshot: None,
        skipped,
        sessions: None,
    })
}

/// Push de-duplication state restored from a snapshot.
#[derive(Debug, Clone, Default)]
pub struct RestoredSessions {
    /// Stored seq_nos per session.
    pub sessions: std::collections::HashMap<String, PushSession>,
    /// Steps accepted by pushes.
    pub pushed_steps: u64,
    /// Pushes acknowledged as duplicates.
    pub duplicate_pushes: u64,
}

/// Applies one log record (`kind`, payload) to an agent: the decoding and the live
/// validation and ingestion path belong to the conversion side (`service::convert`).
pub type ApplyRecord = dyn Fn(&AgentHandle, u8, &[u8]) -> Result<()> + Send + Sync;

/// Replays `dir`'s log from `from` into `handle` through `apply` and attaches the journal.
pub fn replay_log(
    handle: &AgentHandle,
    dir: PathBuf,
    from: Option<u64>,
    settings: &DurabilitySettings,
    apply_record: &ApplyRecord,
) -> Result<(u64, Option<String>)> {
    let start = from.unwrap_or(0);
    let grad_steps = handle.engine().counters.grad_steps;
    let mut apply = |lsn: u64, kind: u8, payload: &[u8]| -> Result<()> {
        apply_record(handle, kind, payload).map_err(|e| {
            DiceError::FailedPrecondition(format!(
                "replaying log record {lsn} of agent {:?}: {e}",
                handle.id
            ))
        })
    };
    let (journal, rec) = Journal::open(dir, start, from, grad_steps, settings, &mut apply)?;
    let damage = rec.damage.map(|d| d.to_string());
    if let Some(d) = &damage {
        tracing::error!(agent = %handle.id, "log damage: {d}");
    }
    handle.attach_journal(journal);
    Ok((rec.applied, damage))
}

/// Encodes an `UploadDemos` call's episodes as a log record.
pub fn demos_record(episodes: &[pb::Episode]) -> Vec<u8> {
    let mut out = Vec::new();
    for ep in episodes {
        ep.encode_length_delimited(&mut out)
            .expect("encoding into a Vec cannot fail");
    }
    out
}

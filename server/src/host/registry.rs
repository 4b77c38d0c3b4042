//! The agents a server hosts, by id, and their checkpoints on disk.

use super::batcher::BatchLimits;
use super::durable::DurabilitySettings;
use super::durable::{self, AgentRecovery, Journal};
use super::handle::AgentHandle;
use super::quota::QuotaLimits;
use crate::agent::normalize::Normalizer;
use crate::agent::Agent;
use crate::config::Config;
use crate::error::{DiceError, Result};
use std::collections::{BTreeMap, HashSet};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, RwLock};
use tch::Device;

/// Server-wide settings shared by every agent.
#[derive(Debug, Clone)]
pub struct RegistryOptions {
    /// Checkpoints live in `data_dir/checkpoints/<name>`.
    pub data_dir: PathBuf,
    /// Compute device.
    pub device: Device,
    /// Batching limits of every agent.
    pub limits: BatchLimits,
    /// Request quotas of every agent.
    pub quota: QuotaLimits,
    /// Most agents hosted at once.
    pub max_agents: usize,
    /// Write-ahead log and snapshots under `data_dir/durable`, when on.
    pub durability: Option<DurabilitySettings>,
}

/// Every hosted agent, by id.
pub struct Registry {
    /// Settings.
    pub opts: RegistryOptions,
    agents: RwLock<BTreeMap<String, Arc<AgentHandle>>>,
    /// Ids being created (so two creates of one id cannot both write its durable files).
    creating: std::sync::Mutex<HashSet<String>>,
    next_id: AtomicU64,
}

/// Releases an id reservation on drop.
struct Reservation<'a> {
    registry: &'a Registry,
    id: String,
}

impl Drop for Reservation<'_> {
    fn drop(&mut self) {
        self.registry
            .creating
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .remove(&self.id);
    }
}

impl Registry {
    /// An empty registry.
    pub fn new(opts: RegistryOptions) -> Self {
        Self {
            opts,
            agents: RwLock::new(BTreeMap::new()),
            creating: std::sync::Mutex::new(HashSet::new()),
            next_id: AtomicU64::new(1),
        }
    }

    /// The agent `id`, or NOT_FOUND.
    pub fn get(&self, id: &str) -> Result<Arc<AgentHandle>> {
        if id.is_empty() {
            return Err(DiceError::invalid("agent_id", "an agent's id", "\"\""));
        }
        let agents = self.agents.read().unwrap_or_else(|e| e.into_inner());
        agents.get(id).cloned().ok_or_else(|| {
            DiceError::NotFound(format!(
                "agent {id:?} (this server has {} agents)",
                agents.len()
            ))
        })
    }

    /// Every agent, by id.
    pub fn list(&self) -> Vec<Arc<AgentHandle>> {
        self.agents
            .read()
            .unwrap_or_else(|e| e.into_inner())
            .values()
            .cloned()
            .collect()
    }

    /// Reserves `id` for a create, or ALREADY_EXISTS when it is in use.
    fn reserve(&self, id: &str) -> Result<Reservation<'_>> {
        let agents = self.agents.read().unwrap_or_else(|e| e.into_inner());
        let mut creating = self.creating.lock().unwrap_or_else(|e| e.into_inner());
        if agents.contains_key(id) || creating.contains(id) {
            return Err(DiceError::AlreadyExists(format!(
                "agent_id: an agent {id:?} already exists on this server (delete it first, or \
                 pick another id)"
            )));
        }
        if agents.len() + creating.len() >= self.opts.max_agents {
            return Err(DiceError::ResourceExhausted(format!(
                "this server hosts {} agents, its limit (limits.max_agents); delete one first",
                agents.len()
            )));
        }
        creating.insert(id.to_string());
        Ok(Reservation {
            registry: self,
            id: id.to_string(),
        })
    }

    /// Creates an agent from a config (untrained) or from a checkpoint (ready). With
    /// durability on, its log is started (and a ready agent snapshotted) before it is
    /// visible, so nothing it acknowledges can miss the log.
    pub fn create(
        &self,
        id: &str,
        source: AgentSource,
        background: bool,
    ) -> Result<Arc<AgentHandle>> {
        let id = if id.is_empty() {
            loop {
                let id = format!("agent-{}", self.next_id.fetch_add(1, Ordering::Relaxed));
                if self.get(&id).is_err() {
                    break id;
                }
            }
        } else {
            check_name("agent_id", id)?.to_string()
        };
        let reservation = self.reserve(&id)?;
        let (agent, ready) = match source {
            AgentSource::Config(cfg) => {
                let norm = Normalizer::identity(cfg.task.obs_dim, cfg.task.act_dim);
                (Agent::new(*cfg, self.opts.device, norm)?, false)
            }
            AgentSource::Checkpoint(name) => (
                Agent::load(
                    &self.saved_checkpoint_dir("checkpoint", &name)?,
                    self.opts.device,
                )?,
                true,
            ),
        };
        let handle = self.new_handle(id.clone(), agent, ready, background);
        if let Some(settings) = &self.opts.durability {
            let started =
                Journal::create(&self.opts.data_dir, &handle.meta(), settings).and_then(|j| {
                    handle.attach_journal(j);
                    handle.snapshot(false)
                });
            if let Err(e) = started {
                handle.stop();
                let _ = std::fs::remove_dir_all(durable::agent_dir(&self.opts.data_dir, &id));
                return Err(e);
            }
        }
        self.agents
            .write()
            .unwrap_or_else(|e| e.into_inner())
            .insert(id, handle.clone());
        drop(reservation);
        Ok(handle)
    }

    fn new_handle(
        &self,
        id: String,
        agent: Agent,
        ready: bool,
        background: bool,
    ) -> Arc<AgentHandle> {
        AgentHandle::new(
            id,
            agent,
            ready,
            background,
            self.opts.limits,
            self.opts.quota,
        )
    }

    /// Rebuilds every agent saved under `data_dir/durable` (see [`durable`]): newest
    /// readable snapshot, then the log after it, each record through `apply` (the
    /// transport's decoder). Background training resumes as it was.
    pub fn recover(&self, apply: &durable::ApplyRecord) -> Result<Vec<AgentRecovery>> {
        let Some(settings) = self.opts.durability.clone() else {
            return Ok(Vec::new());
        };
        let mut out = Vec::new();
        for dir in durable::agent_dirs(&self.opts.data_dir)? {
            let meta = durable::read_meta(&dir)?;
            check_name("agent.json id", &meta.id)?;
            let durable::Restored {
                agent,
                snapshot: snap,
                skipped,
                sessions,
            } = durable::restore_agent(&dir, &meta, self.opts.device)?;
            let handle = self.new_handle(meta.id.clone(), agent, snap.is_some(), false);
            if let Some(s) = sessions {
                handle.restore_sessions(s);
            }
            let (replayed, damage) =
                durable::replay_log(&handle, dir, snap.as_ref().map(|s| s.1), &settings, apply)?;
            handle.set_background(meta.background)?;
            if let Some(n) = meta
                .id
                .strip_prefix("agent-")
                .and_then(|n| n.parse::<u64>().ok())
            {
                self.next_id.fetch_max(n + 1, Ordering::Relaxed);
            }
            self.agents
                .write()
                .unwrap_or_else(|e| e.into_inner())
                .insert(meta.id.clone(), handle);
            out.push(AgentRecovery {
                id: meta.id,
                snapshot: snap.map(|s| s.0),
                skipped_snapshots: skipped,
                replayed,
                damage,
            });
        }
        Ok(out)
    }

    /// Removes an agent and stops its learner.
    pub fn delete(&self, id: &str) -> Result<()> {
        let handle = self
            .agents
            .write()
            .unwrap_or_else(|e| e.into_inner())
            .remove(id);
        let handle = handle.ok_or_else(|| DiceError::NotFound(format!("agent {id:?}")))?;
        handle.stop();
        let pretrain = self.pretrain_dir(id);
        if pretrain.exists() {
            std::fs::remove_dir_all(&pretrain).map_err(|e| DiceError::io(&pretrain, e))?;
        }
        if self.opts.durability.is_some() {
            // Renamed first, so a crash mid-removal never leaves a folder that resumes.
            let dir = durable::agent_dir(&self.opts.data_dir, id);
            if dir.exists() {
                let trash = dir.with_file_name(format!(".deleted-{id}-{}", std::process::id()));
                std::fs::rename(&dir, &trash).map_err(|e| DiceError::io(&dir, e))?;
                std::fs::remove_dir_all(&trash).map_err(|e| DiceError::io(&trash, e))?;
            }
        }
        Ok(())
    }

    /// `data_dir/pretrain/<id>`: the prior checkpoints of an agent's pretraining.
    pub fn pretrain_dir(&self, id: &str) -> PathBuf {
        self.opts.data_dir.join("pretrain").join(id)
    }

    /// `data_dir/checkpoints/<name>` after checking the name.
    pub fn checkpoint_dir(&self, name: &str) -> Result<PathBuf> {
        Ok(self.checkpoints_root().join(check_name("name", name)?))
    }

    /// `data_dir/checkpoints`.
    pub fn checkpoints_root(&self) -> PathBuf {
        self.opts.data_dir.join("checkpoints")
    }

    /// The folders of every saved checkpoint (those with a manifest), sorted by name.
    pub fn saved_checkpoints(&self) -> Vec<PathBuf> {
        let mut dirs: Vec<PathBuf> = std::fs::read_dir(self.checkpoints_root())
            .into_iter()
            .flatten()
            .flatten()
            .filter(|e| !e.file_name().to_string_lossy().starts_with('.'))
            .map(|e| e.path())
            .filter(|p| p.join("manifest.json").exists())
            .collect();
        dirs.sort();
        dirs
    }

    /// The folder of saved checkpoint `name` (sent as `field`), or NOT_FOUND naming the
    /// saved ones (never a server path).
    pub fn saved_checkpoint_dir(&self, field: &str, name: &str) -> Result<PathBuf> {
        let dir = self.checkpoints_root().join(check_name(field, name)?);
        if dir.join("manifest.json").exists() {
            return Ok(dir);
        }
        let saved: Vec<String> = self
            .saved_checkpoints()
            .iter()
            .filter_map(|p| Some(p.file_name()?.to_string_lossy().to_string()))
            .collect();
        Err(DiceError::NotFound(format!(
            "{field}: no saved checkpoint {name:?} on this server (saved: {})",
            if saved.is_empty() {
                "none".to_string()
            } else {
                saved.join(", ")
            }
        )))
    }

    /// Saves `handle` as checkpoint `name`: written to a temporary folder, then renamed
    /// over any old one, so a checkpoint is never half-written.
    pub fn save(&self, handle: &AgentHandle, name: &str) -> Result<PathBuf> {
        let dir = self.checkpoint_dir(name)?;
        let tmp = self
            .checkpoints_root()
            .join(format!(".{name}.tmp-{}", std::process::id()));
        handle.with_agent(|agent, _| {
            let _ = std::fs::remove_dir_all(&tmp);
            agent.save(&tmp)?;
            let old = self
                .checkpoints_root()
                .join(format!(".{name}.old-{}", std::process::id()));
            if dir.exists() {
                std::fs::rename(&dir, &old).map_err(|e| DiceError::io(&dir, e))?;
            }
            std::fs::rename(&tmp, &dir).map_err(|e| DiceError::io(&dir, e))?;
            let _ = std::fs::remove_dir_all(&old);
            Ok(())
        })?;
        Ok(dir)
    }

    /// Replaces `handle`'s state with checkpoint `name` ([`AgentHandle::replace`]).
    pub fn load(&self, handle: &AgentHandle, name: &str) -> Result<()> {
        let agent = Agent::load(&self.saved_checkpoint_dir("name", name)?, self.opts.device)?;
        handle.with_agent(|_, _| Ok(()))?;
        handle.replace(agent);
        handle.snapshot(false)?;
        Ok(())
    }
}

/// Where a new agent comes from.
pub enum AgentSource {
    /// A resolved config: untrained prior, identity normaliser until pretraining.
    Config(Box<Config>),
    /// A saved checkpoint name.
    Checkpoint(String),
}

/// Refuses names that are not `[A-Za-z0-9_.-]{1,64}` (no path separators, no leading dot).
pub fn check_name<'a>(field: &str, name: &'a str) -> Result<&'a str> {
    let ok = (1..=64).contains(&name.len())
        && !name.starts_with('.')
        && name
            .chars()
            .all(|c| c.is_ascii_alphanumeric() || "_.-".contains(c));
    if ok {
        Ok(name)
    } else {
        Err(DiceError::invalid(
            field,
            "1-64 characters of [A-Za-z0-9_.-], not starting with '.'",
            format!("{name:?}"),
        ))
    }
}

/// Size of every file under `dir`, in bytes.
pub fn dir_bytes(dir: &Path) -> u64 {
    std::fs::read_dir(dir)
        .map(|rd| {
            rd.flatten()
                .filter_map(|e| e.metadata().ok())
                .filter(|m| m.is_file())
                .map(|m| m.len())
                .sum()
        })
        .unwrap_or(0)
}

/// A small CPU registry under `dir` for tests (here and in the service's).
#[cfg(test)]
pub(crate) fn test_registry(dir: &Path, durability: Option<DurabilitySettings>) -> Registry {
    Registry::new(RegistryOptions {
        data_dir: dir.to_path_buf(),
        device: Device::Cpu,
        limits: BatchLimits {
            max_rows: 64,
            max_wait_us: 0,
        },
        quota: QuotaLimits {
            max_concurrent_requests: 8,
            max_queued_rows: 1024,
            max_staged_steps: 10_000,
        },
        max_agents: 4,
        durability,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn registry(dir: &Path) -> Registry {
        test_registry(dir, None)
    }

    #[test]
    fn ids_in_use_and_missing_checkpoints_get_their_own_codes() {
        let dir = std::env::temp_dir().join(format!("dice-registry-{}", std::process::id()));
        std::fs::create_dir_all(dir.join("checkpoints/kept")).unwrap();
        std::fs::write(dir.join("checkpoints/kept/manifest.json"), "{}").unwrap();
        std::fs::create_dir_all(dir.join("checkpoints/no-manifest")).unwrap();
        let reg = registry(&dir);
        // A folder without a manifest is not a saved checkpoint.
        let names: Vec<_> = reg
            .saved_checkpoints()
            .iter()
            .map(|p| p.file_name().unwrap().to_string_lossy().to_string())
            .collect();
        assert_eq!(names, ["kept"]);
        assert!(reg.saved_checkpoint_dir("name", "kept").is_ok());
        let e = reg.saved_checkpoint_dir("name", "gone").unwrap_err();
        assert!(matches!(e, DiceError::NotFound(_)), "{e}");
        let msg = e.to_string();
        assert!(
            msg.contains("\"gone\"") && msg.contains("saved: kept"),
            "{msg}"
        );
        assert!(
            !msg.contains(&dir.display().to_string()),
            "a server path leaked: {msg}"
        );
        // A reserved id is taken until the reservation ends.
        let held = reg.reserve("a").unwrap();
        let e = reg.reserve("a").err().expect("the id is in use");
        assert!(matches!(e, DiceError::AlreadyExists(_)), "{e}");
        drop(held);
        assert!(reg.reserve("a").is_ok());
        std::fs::remove_dir_all(&dir).ok();
    }
}

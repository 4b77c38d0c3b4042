//! The agents a server hosts, by id, and their checkpoints on disk.

use super::batcher::BatchLimits;
use super::handle::AgentHandle;
use crate::agent::normalize::Normalizer;
use crate::agent::Agent;
use crate::config::Config;
use crate::error::{DiceError, Result};
use std::collections::BTreeMap;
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
}

/// Every hosted agent, by id.
pub struct Registry {
    /// Settings.
    pub opts: RegistryOptions,
    agents: RwLock<BTreeMap<String, Arc<AgentHandle>>>,
    next_id: AtomicU64,
}

impl Registry {
    /// An empty registry.
    pub fn new(opts: RegistryOptions) -> Self {
        Self {
            opts,
            agents: RwLock::new(BTreeMap::new()),
            next_id: AtomicU64::new(1),
        }
    }

    /// The agent `id`, or NOT_FOUND.
    pub fn get(&self, id: &str) -> Result<Arc<AgentHandle>> {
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

    /// Creates an agent from a config (untrained) or from a checkpoint (ready).
    pub fn create(
        &self,
        id: &str,
        source: AgentSource,
        background: bool,
    ) -> Result<Arc<AgentHandle>> {
        let id = if id.is_empty() {
            format!("agent-{}", self.next_id.fetch_add(1, Ordering::Relaxed))
        } else {
            check_name("agent_id", id)?.to_string()
        };
        if self.get(&id).is_ok() {
            return Err(DiceError::invalid("agent_id", "an id not in use", id));
        }
        let (agent, ready) = match source {
            AgentSource::Config(cfg) => {
                let norm = Normalizer::identity(cfg.task.obs_dim, cfg.task.act_dim);
                (Agent::new(*cfg, self.opts.device, norm)?, false)
            }
            AgentSource::Checkpoint(name) => (
                Agent::load(&self.checkpoint_dir(&name)?, self.opts.device)?,
                true,
            ),
        };
        let handle = AgentHandle::new(id.clone(), agent, ready, background, self.opts.limits);
        let mut agents = self.agents.write().unwrap_or_else(|e| e.into_inner());
        if agents.contains_key(&id) {
            handle.stop();
            return Err(DiceError::invalid("agent_id", "an id not in use", id));
        }
        agents.insert(id, handle.clone());
        Ok(handle)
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
        Ok(())
    }

    /// `data_dir/checkpoints/<name>` after checking the name.
    pub fn checkpoint_dir(&self, name: &str) -> Result<PathBuf> {
        Ok(self.checkpoints_root().join(check_name("name", name)?))
    }

    /// `data_dir/checkpoints`.
    pub fn checkpoints_root(&self) -> PathBuf {
        self.opts.data_dir.join("checkpoints")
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

    /// Replaces `handle`'s state with checkpoint `name`.
    pub fn load(&self, handle: &AgentHandle, name: &str) -> Result<()> {
        let agent = Agent::load(&self.checkpoint_dir(name)?, self.opts.device)?;
        handle.with_agent(|_, _| Ok(()))?;
        handle.install(agent, true);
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

//! Checkpoints: one folder of safetensors files (prior EMA weights, actor, critics, target
//! critics, both optimisers), the replay buffers (`replay_*.bin`) and `manifest.json`
//! (config, normaliser, counters, versions, the random stream's position and the vector-step
//! clock, so training continues exactly where it stopped).
//! Every file is written to a temporary name and renamed; the manifest goes last, so a
//! folder with a manifest is always complete.

use super::clock::EnvClock;
use super::normalize::Normalizer;
use super::{Agent, Counters};
use crate::config::Config;
use crate::error::{DiceError, Result};
use crate::nets::store::{load_var_store, read_tensors, save_var_store, write_tensors};
use crate::replay::{MixedReplay, ReplayBuffer};
use rand::SeedableRng;
use rand_chacha::ChaCha12Rng;
use serde::{Deserialize, Serialize};
use std::io::Write;
use std::path::Path;
use tch::Device;

/// Manifest format version; bump on layout changes. Version 2 added CRC-32 checksums of
/// every file; version 1 checkpoints (sizes only) still load.
pub const FORMAT_VERSION: u32 = 2;

/// `manifest.json`.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Manifest {
    /// Always `dice-checkpoint`.
    pub format: String,
    /// [`FORMAT_VERSION`] at write time.
    pub format_version: u32,
    /// `dice-server` version that wrote it.
    pub dice_version: String,
    /// `tch` version it was written with.
    pub tch_version: String,
    /// The resolved config as TOML.
    pub config: String,
    /// Normalisation statistics.
    pub normalizer: Normalizer,
    /// Counters at save time.
    pub counters: Counters,
    /// Files of the checkpoint with their sizes in bytes.
    pub files: Vec<(String, u64)>,
    /// CRC-32 of every file (format version 2; empty in version 1).
    #[serde(default)]
    pub checksums: Vec<(String, u32)>,
    /// Position of the agent's random stream (absent before it was kept: a loaded agent
    /// then starts a fresh stream from its seed).
    #[serde(default)]
    pub rng: Option<RngState>,
    /// The vector-step clock's view of the envs pushing (absent: empty).
    #[serde(default)]
    pub clock: Option<EnvClock>,
}

/// Where a ChaCha stream stands: seed, stream id and word position (as a decimal string,
/// since JSON numbers stop at 2^53).
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct RngState {
    /// The 32-byte key, hex.
    pub seed: String,
    /// The stream id.
    pub stream: u64,
    /// The position in 32-bit words.
    pub word_pos: String,
}

impl RngState {
    /// The state of `rng`.
    pub fn of(rng: &ChaCha12Rng) -> Self {
        Self {
            seed: rng.get_seed().iter().map(|b| format!("{b:02x}")).collect(),
            stream: rng.get_stream(),
            word_pos: rng.get_word_pos().to_string(),
        }
    }

    /// The generator at this state, or why the state is unreadable.
    pub fn restore(&self) -> std::result::Result<ChaCha12Rng, String> {
        let bytes: Vec<u8> = (0..self.seed.len())
            .step_by(2)
            .map(|i| u8::from_str_radix(self.seed.get(i..i + 2).unwrap_or("?"), 16))
            .collect::<std::result::Result<_, _>>()
            .map_err(|e| format!("rng.seed: expected 64 hex digits: {e}"))?;
        let seed: [u8; 32] = bytes
            .try_into()
            .map_err(|b: Vec<u8>| format!("rng.seed: expected 32 bytes, got {}", b.len()))?;
        let pos: u128 = self
            .word_pos
            .parse()
            .map_err(|e| format!("rng.word_pos: expected a decimal integer: {e}"))?;
        let mut rng = ChaCha12Rng::from_seed(seed);
        rng.set_stream(self.stream);
        rng.set_word_pos(pos);
        Ok(rng)
    }
}

/// CRC-32 of a file's bytes.
fn file_crc(path: &Path) -> Result<u32> {
    use std::io::Read;
    let mut f = std::fs::File::open(path).map_err(|e| DiceError::io(path, e))?;
    let mut h = crc32fast::Hasher::new();
    let mut buf = vec![0u8; 1 << 20];
    loop {
        let n = f.read(&mut buf).map_err(|e| DiceError::io(path, e))?;
        if n == 0 {
            return Ok(h.finalize());
        }
        h.update(&buf[..n]);
    }
}

const FILES: [&str; 6] = [
    "prior",
    "actor",
    "critic",
    "target",
    "actor_opt",
    "critic_opt",
];

/// Writes a replay buffer atomically.
fn write_replay(buf: &ReplayBuffer, path: &Path) -> Result<()> {
    let tmp = path.with_extension("bin.tmp");
    let file = std::fs::File::create(&tmp).map_err(|e| DiceError::io(&tmp, e))?;
    let mut w = std::io::BufWriter::new(file);
    buf.write_to(&mut w)?;
    w.flush().map_err(|e| DiceError::io(&tmp, e))?;
    drop(w);
    std::fs::rename(&tmp, path).map_err(|e| DiceError::io(path, e))
}

/// Reads a replay buffer if the checkpoint has one (older checkpoints may not).
fn read_replay(path: &Path) -> Result<Option<ReplayBuffer>> {
    if !path.exists() {
        return Ok(None);
    }
    let file = std::fs::File::open(path).map_err(|e| DiceError::io(path, e))?;
    ReplayBuffer::read_from(&mut std::io::BufReader::new(file))
        .map(Some)
        .map_err(|e| DiceError::Corrupt {
            path: path.display().to_string(),
            reason: e.to_string(),
        })
}

impl Agent {
    /// Saves the agent into folder `dir` (created if needed).
    pub fn save(&self, dir: &Path) -> Result<()> {
        std::fs::create_dir_all(dir).map_err(|e| DiceError::io(dir, e))?;
        let p = |name: &str| dir.join(format!("{name}.safetensors"));
        save_var_store(&self.nets.prior_vs, &p("prior"))?;
        save_var_store(&self.nets.actor_vs, &p("actor"))?;
        save_var_store(&self.nets.critic_vs, &p("critic"))?;
        save_var_store(&self.nets.target_vs, &p("target"))?;
        write_tensors(&self.actor_opt.state(), &p("actor_opt"))?;
        write_tensors(&self.critic_opt.state(), &p("critic_opt"))?;
        for (buf, name) in [
            (&self.replay.demo, "replay_demo"),
            (&self.replay.online, "replay_online"),
        ] {
            write_replay(buf, &dir.join(format!("{name}.bin")))?;
        }
        let names = FILES.iter().map(|f| format!("{f}.safetensors")).chain([
            "replay_demo.bin".to_string(),
            "replay_online.bin".to_string(),
        ]);
        let (mut files, mut checksums) = (Vec::new(), Vec::new());
        for name in names {
            let path = dir.join(&name);
            let len = std::fs::metadata(&path)
                .map_err(|e| DiceError::io(&path, e))?
                .len();
            checksums.push((name.clone(), file_crc(&path)?));
            files.push((name, len));
        }
        let manifest = Manifest {
            format: "dice-checkpoint".into(),
            format_version: FORMAT_VERSION,
            dice_version: env!("CARGO_PKG_VERSION").into(),
            tch_version: "0.27.0".into(),
            config: self.cfg.to_toml(),
            normalizer: self.norm.clone(),
            counters: self.counters.clone(),
            files,
            checksums,
            rng: Some(RngState::of(&self.rng)),
            clock: Some(self.clock.clone()),
        };
        let path = dir.join("manifest.json");
        let tmp = dir.join("manifest.json.tmp");
        let text =
            serde_json::to_string_pretty(&manifest).expect("manifest serialises. This is a bug.");
        std::fs::write(&tmp, text).map_err(|e| DiceError::io(&tmp, e))?;
        std::fs::rename(&tmp, &path).map_err(|e| DiceError::io(&path, e))
    }

    /// Reads a checkpoint's manifest.
    pub fn read_manifest(dir: &Path) -> Result<Manifest> {
        let path = dir.join("manifest.json");
        let text = std::fs::read_to_string(&path).map_err(|e| DiceError::io(&path, e))?;
        let m: Manifest = serde_json::from_str(&text).map_err(|e| DiceError::Corrupt {
            path: path.display().to_string(),
            reason: e.to_string(),
        })?;
        if m.format != "dice-checkpoint" || m.format_version > FORMAT_VERSION {
            return Err(DiceError::Corrupt {
                path: path.display().to_string(),
                reason: format!(
                    "format {} v{} is not readable by v{FORMAT_VERSION}",
                    m.format, m.format_version
                ),
            });
        }
        for (name, len) in &m.files {
            let f = dir.join(name);
            let actual = std::fs::metadata(&f)
                .map_err(|e| DiceError::io(&f, e))?
                .len();
            if actual != *len {
                return Err(DiceError::Corrupt {
                    path: f.display().to_string(),
                    reason: format!("expected {len} bytes, found {actual} (truncated?)"),
                });
            }
        }
        Ok(m)
    }

    /// Reads a checkpoint's manifest and checks every file's CRC-32 (version 2 and later;
    /// version 1 has sizes only, checked by [`Agent::read_manifest`]).
    pub fn verify(dir: &Path) -> Result<Manifest> {
        let m = Self::read_manifest(dir)?;
        for (name, want) in &m.checksums {
            let f = dir.join(name);
            let got = file_crc(&f)?;
            if got != *want {
                return Err(DiceError::Corrupt {
                    path: f.display().to_string(),
                    reason: format!("CRC-32 {got:08x} does not match the manifest's {want:08x}"),
                });
            }
        }
        Ok(m)
    }

    /// Loads an agent saved by [`Agent::save`] onto `device` (replay buffers start empty).
    pub fn load(dir: &Path, device: Device) -> Result<Self> {
        let m = Self::verify(dir)?;
        let cfg = Config::from_toml(&m.config)?;
        let mut agent = Agent::build(cfg, device, m.normalizer, false)?;
        let p = |name: &str| dir.join(format!("{name}.safetensors"));
        load_var_store(&mut agent.nets.prior_vs, &p("prior"))?;
        load_var_store(&mut agent.nets.actor_vs, &p("actor"))?;
        load_var_store(&mut agent.nets.critic_vs, &p("critic"))?;
        load_var_store(&mut agent.nets.target_vs, &p("target"))?;
        for (opt, name) in [
            (&mut agent.actor_opt, "actor_opt"),
            (&mut agent.critic_opt, "critic_opt"),
        ] {
            let t = read_tensors(&p(name))?;
            opt.load_state(&t).map_err(|reason| DiceError::Corrupt {
                path: p(name).display().to_string(),
                reason,
            })?;
        }
        agent.finalize_prior();
        agent.nets.refresh_copies();
        let demo = read_replay(&dir.join("replay_demo.bin"))?;
        let online = read_replay(&dir.join("replay_online.bin"))?;
        if let (Some(demo), Some(online)) = (demo, online) {
            agent.replay = MixedReplay::new(demo, online)?;
        }
        agent.counters = m.counters;
        agent.counters.policy_version += 1;
        if let Some(state) = &m.rng {
            agent.rng = state.restore().map_err(|reason| DiceError::Corrupt {
                path: dir.join("manifest.json").display().to_string(),
                reason,
            })?;
        }
        agent.clock = m.clock.unwrap_or_default();
        Ok(agent)
    }
}

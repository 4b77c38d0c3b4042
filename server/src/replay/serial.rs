//! Replay checkpoints: a small little-endian header (magic, version, config, ring position,
//! counters) followed by each column's stored rows as little-endian `f32`.

use std::io::{Read, Write};

use super::buffer::{widths, Columns};
use super::{ReplayBuffer, ReplayConfig, ReplayError};

/// File magic; the trailing digits are the format version.
const MAGIC: &[u8; 8] = b"DICERB01";
/// f32 values converted per I/O chunk (256 KiB), so huge buffers never need a second copy.
const CHUNK: usize = 65_536;

fn write_u64(w: &mut impl Write, v: u64) -> std::io::Result<()> {
    w.write_all(&v.to_le_bytes())
}

fn read_u64(r: &mut impl Read) -> std::io::Result<u64> {
    let mut b = [0u8; 8];
    r.read_exact(&mut b)?;
    Ok(u64::from_le_bytes(b))
}

/// Reads 8 bytes and checks they are `magic`.
fn read_magic(r: &mut impl Read, magic: &[u8; 8]) -> Result<(), ReplayError> {
    let mut got = [0u8; 8];
    r.read_exact(&mut got)?;
    if &got != magic {
        return Err(ReplayError::Format(format!(
            "expected magic {:?}, got {:?}",
            String::from_utf8_lossy(magic),
            String::from_utf8_lossy(&got)
        )));
    }
    Ok(())
}

/// Writes `values` as little-endian f32, converted in bounded chunks.
fn write_f32_values(w: &mut impl Write, values: &[f32]) -> std::io::Result<()> {
    let mut bytes = Vec::with_capacity(4 * values.len().min(CHUNK));
    for chunk in values.chunks(CHUNK) {
        bytes.clear();
        bytes.extend(chunk.iter().flat_map(|v| v.to_le_bytes()));
        w.write_all(&bytes)?;
    }
    Ok(())
}

fn read_usize(r: &mut impl Read, field: &str) -> Result<usize, ReplayError> {
    let v = read_u64(r)?;
    usize::try_from(v).map_err(|_| ReplayError::Format(format!("{field} = {v} exceeds usize")))
}

fn to_u64(v: usize) -> u64 {
    // usize is at most 64 bits on every supported target.
    v as u64
}

/// Reads `count` little-endian f32 values, in bounded chunks so a corrupt header cannot force
/// one huge allocation before the data runs out.
fn read_f32s(r: &mut impl Read, count: usize) -> Result<Vec<f32>, ReplayError> {
    let mut out = Vec::with_capacity(count.min(CHUNK));
    let mut bytes = vec![0u8; 4 * count.min(CHUNK)];
    while out.len() < count {
        let n = (count - out.len()).min(CHUNK);
        r.read_exact(&mut bytes[..4 * n])?;
        out.extend(
            bytes[..4 * n]
                .chunks_exact(4)
                .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]])),
        );
    }
    Ok(out)
}

impl ReplayBuffer {
    /// Writes the buffer (config dims, ring position, counters, columns) to `w`.
    pub fn write_to(&self, w: &mut impl Write) -> Result<(), ReplayError> {
        let cfg = &self.cfg;
        w.write_all(MAGIC)?;
        for v in [
            cfg.obs_dim,
            cfg.act_dim,
            cfg.horizon,
            cfg.n_step,
            cfg.capacity,
            cfg.proposals,
            cfg.proposal_dim,
        ] {
            write_u64(w, to_u64(v))?;
        }
        w.write_all(&cfg.gamma.to_le_bytes())?;
        w.write_all(&[u8::from(cfg.timeout_as_terminal), u8::from(self.demo)])?;
        for v in [to_u64(self.len), to_u64(self.next), self.total_inserted] {
            write_u64(w, v)?;
        }
        for col in &self.cols.data {
            write_f32_values(w, col)?;
        }
        Ok(())
    }

    /// Reads a buffer written by [`ReplayBuffer::write_to`], checking the header invariants.
    /// The stored config is restored as is; compare `config()` with the run's config if needed.
    pub fn read_from(r: &mut impl Read) -> Result<Self, ReplayError> {
        read_magic(r, MAGIC)?;
        let obs_dim = read_usize(r, "obs_dim")?;
        let act_dim = read_usize(r, "act_dim")?;
        let horizon = read_usize(r, "horizon")?;
        let n_step = read_usize(r, "n_step")?;
        let capacity = read_usize(r, "capacity")?;
        let proposals = read_usize(r, "proposals")?;
        let proposal_dim = read_usize(r, "proposal_dim")?;
        let mut gamma = [0u8; 4];
        r.read_exact(&mut gamma)?;
        let mut flags = [0u8; 2];
        r.read_exact(&mut flags)?;
        let cfg = ReplayConfig {
            obs_dim,
            act_dim,
            horizon,
            gamma: f32::from_le_bytes(gamma),
            n_step,
            capacity,
            timeout_as_terminal: flags[0] != 0,
            proposals,
            proposal_dim,
        };
        cfg.validate()?;
        let len = read_usize(r, "len")?;
        let next = read_usize(r, "next")?;
        let total_inserted = read_u64(r)?;
        let ring_ok = if len < capacity {
            next == len
        } else {
            len == capacity && next < capacity
        };
        if !ring_ok || total_inserted < to_u64(len) {
            return Err(ReplayError::Format(format!(
                "inconsistent ring: len {len}, next {next}, capacity {capacity}, \
                 total_inserted {total_inserted}"
            )));
        }
        let mut cols = Columns::default();
        for (col, w) in cols.data.iter_mut().zip(widths(&cfg)) {
            let count = len
                .checked_mul(w)
                .ok_or_else(|| ReplayError::Format(format!("column size {len} x {w} overflows")))?;
            *col = read_f32s(r, count)?;
        }
        Ok(Self {
            cfg,
            demo: flags[1] != 0,
            cols,
            len,
            next,
            total_inserted,
        })
    }

    /// The buffer as checkpoint bytes; see [`ReplayBuffer::write_to`].
    pub fn to_bytes(&self) -> Vec<u8> {
        let mut out = Vec::with_capacity(96 + self.len * self.bytes_per_transition());
        self.write_to(&mut out)
            .expect("writing to a Vec<u8> cannot fail; this is a bug");
        out
    }

    /// Parses checkpoint bytes; trailing bytes are an error.
    pub fn from_bytes(bytes: &[u8]) -> Result<Self, ReplayError> {
        let mut reader = bytes;
        let buf = Self::read_from(&mut reader)?;
        if !reader.is_empty() {
            return Err(ReplayError::Format(format!(
                "expected end of data, got {} trailing bytes",
                reader.len()
            )));
        }
        Ok(buf)
    }
}

/// Stager file magic; the trailing digits are the format version.
const STAGER_MAGIC: &[u8; 8] = b"DICEST01";

fn write_f32s(w: &mut impl Write, values: &[f32]) -> std::io::Result<()> {
    write_u64(w, to_u64(values.len()))?;
    write_f32_values(w, values)
}

fn read_f32_vec(r: &mut impl Read, field: &str) -> Result<Vec<f32>, ReplayError> {
    let n = read_usize(r, field)?;
    read_f32s(r, n)
}

impl super::EpisodeStager {
    /// Writes the open episodes (by env id, in id order) to `w`.
    pub fn write_to(&self, w: &mut impl Write) -> Result<(), ReplayError> {
        w.write_all(STAGER_MAGIC)?;
        let mut ids: Vec<&u64> = self.open.keys().collect();
        ids.sort();
        write_u64(w, to_u64(ids.len()))?;
        for id in ids {
            let s = &self.open[id];
            write_u64(w, *id)?;
            for col in [&s.obs, &s.actions, &s.rewards, &s.proposals] {
                write_f32s(w, col)?;
            }
        }
        Ok(())
    }

    /// Replaces the open episodes with those written by [`EpisodeStager::write_to`],
    /// checking every length against this stager's shapes.
    pub fn read_from(&mut self, r: &mut impl Read) -> Result<(), ReplayError> {
        read_magic(r, STAGER_MAGIC)?;
        let n = read_usize(r, "open episodes")?;
        let mut open = std::collections::HashMap::new();
        for _ in 0..n {
            let id = read_u64(r)?;
            let staged = super::stager::Staged {
                obs: read_f32_vec(r, "obs")?,
                actions: read_f32_vec(r, "actions")?,
                rewards: read_f32_vec(r, "rewards")?,
                proposals: read_f32_vec(r, "proposals")?,
            };
            let t = staged.rewards.len();
            let cfg = &self.cfg;
            let props = cfg.proposals * cfg.proposal_width();
            if staged.obs.len() != t * cfg.obs_dim
                || staged.actions.len() != t * cfg.act_dim
                || staged.proposals.len() != t * props
            {
                return Err(ReplayError::Format(format!(
                    "env {id}: {t} staged steps with {} obs, {} action and {} proposal values \
                     do not match obs_dim {}, act_dim {} and {props} proposal values per step",
                    staged.obs.len(),
                    staged.actions.len(),
                    staged.proposals.len(),
                    cfg.obs_dim,
                    cfg.act_dim
                )));
            }
            open.insert(id, staged);
        }
        self.open = open;
        Ok(())
    }
}

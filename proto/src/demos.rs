//! Demonstration files: a sequence of length-delimited `dice.v1.Episode` messages (prost
//! `encode_length_delimited`, i.e. a varint byte length before each message), the format
//! `dice demos` writes and `dice finetune --demos` reads.
//!
//! ```
//! use dice_proto::demos::{episode, read_episodes, write_episodes};
//!
//! let path = std::env::temp_dir().join(format!("doc-demos-{}.pb", std::process::id()));
//! // One step: two observations (before and after the action), one action, one reward.
//! let ep = episode(&[0.0; 12], &[0.5, -0.5], &[1.0], true, 6, 2);
//! write_episodes(&path, &[ep.clone()]).unwrap();
//! assert_eq!(read_episodes(&path).unwrap(), vec![ep]);
//! # std::fs::remove_file(&path).unwrap();
//! ```

use std::io::Write;
use std::path::{Path, PathBuf};

use prost::Message;

use crate::pb;
use crate::tensor::{f32_tensor, to_f32, TensorError};

/// Why a demo file could not be read or written.
#[derive(Debug, thiserror::Error)]
pub enum DemoError {
    /// Reading, writing or renaming the file failed.
    #[error("{}: {error}", path.display())]
    Io {
        /// The file.
        path: PathBuf,
        /// The I/O error.
        error: std::io::Error,
    },
    /// An episode's bytes do not decode (truncated or not a demo file).
    #[error("{}: episode {index} (at byte {offset}) is corrupt: {error}", path.display())]
    Corrupt {
        /// The file.
        path: PathBuf,
        /// Zero-based index of the episode.
        index: usize,
        /// Byte offset where it starts.
        offset: usize,
        /// The decode error.
        error: prost::DecodeError,
    },
    /// An episode decodes but its tensors are inconsistent.
    #[error("{}: episode {index}: {reason}", path.display())]
    Invalid {
        /// The file.
        path: PathBuf,
        /// Zero-based index of the episode.
        index: usize,
        /// What is wrong.
        reason: String,
    },
}

/// Steps and dimensions of a well-formed episode.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct EpisodeDims {
    /// Steps T.
    pub steps: usize,
    /// Observation dimension.
    pub obs_dim: usize,
    /// Action dimension.
    pub act_dim: usize,
}

/// One demonstration episode of `T = rewards.len()` steps: `obs [T+1, obs_dim]` (the
/// observation before each action, then the final one), `actions [T, act_dim]`, `rewards [T]`.
///
/// # Panics
/// If `obs` does not hold `T + 1` rows of `obs_dim` values or `actions` `T` rows of
/// `act_dim` values.
pub fn episode(
    obs: &[f32],
    actions: &[f32],
    rewards: &[f32],
    terminated: bool,
    obs_dim: usize,
    act_dim: usize,
) -> pb::Episode {
    let t = rewards.len() as i64;
    pb::Episode {
        obs: Some(f32_tensor(obs, &[t + 1, obs_dim as i64])),
        actions: Some(f32_tensor(actions, &[t, act_dim as i64])),
        rewards: Some(f32_tensor(rewards, &[t])),
        terminated,
        ..Default::default()
    }
}

/// Checks that `ep` holds T >= 1 steps of float32 obs (`[T+1, obs_dim]`), actions
/// (`[T, act_dim]`) and rewards (`[T]`).
pub fn episode_dims(ep: &pb::Episode) -> Result<EpisodeDims, String> {
    fn get<'a>(name: &str, t: &'a Option<pb::Tensor>) -> Result<&'a pb::Tensor, String> {
        let t = t.as_ref().ok_or_else(|| format!("{name} is missing"))?;
        to_f32(t).map_err(|e: TensorError| format!("{name}: {e}"))?;
        Ok(t)
    }
    let obs = get("obs", &ep.obs)?;
    let act = get("actions", &ep.actions)?;
    let rew = get("rewards", &ep.rewards)?;
    let steps = match rew.shape.as_slice() {
        [t] if *t >= 1 => *t,
        s => {
            return Err(format!(
                "rewards: expected shape [T] with T >= 1, got {s:?}"
            ))
        }
    };
    let width = |name: &str, shape: &[i64], rows: i64| match shape {
        [t, d] if *t == rows && *d >= 1 => Ok(*d as usize),
        s => Err(format!("{name}: expected shape [{rows}, dim], got {s:?}")),
    };
    Ok(EpisodeDims {
        steps: steps as usize,
        obs_dim: width("obs", &obs.shape, steps + 1)?,
        act_dim: width("actions", &act.shape, steps)?,
    })
}

/// Writes `episodes` to `path` atomically: a temporary file in the same directory, synced,
/// then renamed over `path`. Every episode is checked first; a bad one writes nothing.
pub fn write_episodes(path: impl AsRef<Path>, episodes: &[pb::Episode]) -> Result<(), DemoError> {
    let path = path.as_ref();
    let mut buf = Vec::new();
    for (index, ep) in episodes.iter().enumerate() {
        episode_dims(ep).map_err(|reason| DemoError::Invalid {
            path: path.to_path_buf(),
            index,
            reason,
        })?;
        ep.encode_length_delimited(&mut buf)
            .expect("a Vec grows as needed. This is a bug.");
    }
    let io = |error| DemoError::Io {
        path: path.to_path_buf(),
        error,
    };
    let mut tmp_name = path.file_name().unwrap_or_default().to_os_string();
    tmp_name.push(format!(".tmp-{}", std::process::id()));
    let tmp = path.with_file_name(tmp_name);
    let written = (|| {
        let mut f = std::fs::File::create(&tmp)?;
        f.write_all(&buf)?;
        f.sync_all()?;
        std::fs::rename(&tmp, path)
    })();
    if written.is_err() {
        // Best effort: the temporary file is garbage either way.
        let _ = std::fs::remove_file(&tmp);
    }
    written.map_err(io)
}

/// Reads every episode of the demo file at `path`, checking each one's tensors.
pub fn read_episodes(path: impl AsRef<Path>) -> Result<Vec<pb::Episode>, DemoError> {
    let path = path.as_ref();
    let bytes = std::fs::read(path).map_err(|error| DemoError::Io {
        path: path.to_path_buf(),
        error,
    })?;
    let mut rest: &[u8] = &bytes;
    let mut episodes = Vec::new();
    while !rest.is_empty() {
        let (index, offset) = (episodes.len(), bytes.len() - rest.len());
        let ep = pb::Episode::decode_length_delimited(&mut rest).map_err(|error| {
            DemoError::Corrupt {
                path: path.to_path_buf(),
                index,
                offset,
                error,
            }
        })?;
        episode_dims(&ep).map_err(|reason| DemoError::Invalid {
            path: path.to_path_buf(),
            index,
            reason,
        })?;
        episodes.push(ep);
    }
    Ok(episodes)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn tmp(name: &str) -> PathBuf {
        std::env::temp_dir().join(format!("dice-demos-{}-{name}.pb", std::process::id()))
    }

    fn sample(t: usize) -> pb::Episode {
        let obs: Vec<f32> = (0..(t + 1) * 3).map(|i| i as f32).collect();
        let act: Vec<f32> = (0..t * 2).map(|i| -(i as f32)).collect();
        episode(&obs, &act, &vec![0.0; t], t.is_multiple_of(2), 3, 2)
    }

    #[test]
    fn episodes_round_trip() {
        let path = tmp("round-trip");
        let eps = vec![sample(1), sample(4), sample(7)];
        write_episodes(&path, &eps).unwrap();
        assert_eq!(read_episodes(&path).unwrap(), eps);
        assert_eq!(
            episode_dims(&eps[1]).unwrap(),
            EpisodeDims {
                steps: 4,
                obs_dim: 3,
                act_dim: 2
            }
        );
        write_episodes(&path, &[]).unwrap();
        assert!(read_episodes(&path).unwrap().is_empty());
        std::fs::remove_file(&path).unwrap();
    }

    #[test]
    fn truncated_file_names_file_and_episode() {
        let path = tmp("truncated");
        write_episodes(&path, &[sample(2), sample(3)]).unwrap();
        let bytes = std::fs::read(&path).unwrap();
        std::fs::write(&path, &bytes[..bytes.len() - 5]).unwrap();
        let err = read_episodes(&path).unwrap_err();
        assert!(
            matches!(err, DemoError::Corrupt { index: 1, .. }),
            "{err:?}"
        );
        let text = err.to_string();
        assert!(text.contains("truncated.pb: episode 1 (at byte"), "{text}");
        std::fs::remove_file(&path).unwrap();
    }

    #[test]
    fn inconsistent_episode_is_not_written() {
        let path = tmp("inconsistent");
        let mut bad = sample(3);
        bad.rewards = Some(f32_tensor(&[0.0; 2], &[2]));
        let err = write_episodes(&path, &[sample(1), bad]).unwrap_err();
        assert!(
            err.to_string()
                .contains("episode 1: obs: expected shape [3, dim]"),
            "{err}"
        );
        assert!(!path.exists());
    }

    #[test]
    fn missing_file_is_an_io_error_naming_it() {
        let err = read_episodes("/nonexistent/demos.pb").unwrap_err();
        assert!(
            err.to_string().starts_with("/nonexistent/demos.pb: "),
            "{err}"
        );
    }
}

//! Tensors on the wire <-> host vectors, with validation against the expected shape.
//! Every error names the field, what was expected and what arrived.

use crate::config::{Config, VisionConfig};
use crate::error::{DiceError, Result};
use crate::host::durable::{KIND_DEMOS, KIND_PUSH};
use crate::host::handle::{AgentHandle, PushedStep};
use crate::replay::Episode;
use dice_proto::pb::{self, DType};
#[cfg(test)]
use dice_proto::tensor::{f32_tensor, i64_tensor};
use prost::Message;

/// A tensor's element type, shape and element count, checked against its byte length.
fn header<'a>(
    field: &str,
    t: Option<&'a pb::Tensor>,
    dtype: DType,
) -> Result<(&'a pb::Tensor, usize)> {
    let t = t.ok_or_else(|| {
        DiceError::invalid(field, format!("a {} tensor", dtype.as_str_name()), "none")
    })?;
    let got = DType::try_from(t.dtype).map_or_else(
        |_| format!("dtype {}", t.dtype),
        |d| d.as_str_name().to_string(),
    );
    if t.dtype != dtype as i32 {
        return Err(DiceError::invalid(
            format!("{field}.dtype"),
            dtype.as_str_name(),
            got,
        ));
    }
    if t.shape.iter().any(|&d| d < 0) {
        return Err(DiceError::invalid(
            format!("{field}.shape"),
            "non-negative dimensions",
            format!("{:?}", t.shape),
        ));
    }
    let numel = t
        .shape
        .iter()
        .try_fold(1usize, |n, &d| n.checked_mul(d as usize));
    let item = itemsize(dtype);
    let bytes = numel.and_then(|n| n.checked_mul(item));
    if bytes != Some(t.data.len()) {
        return Err(DiceError::invalid(
            format!("{field}.data"),
            format!(
                "{} bytes for shape {:?} of {}",
                bytes.map_or("too many".to_string(), |b| b.to_string()),
                t.shape,
                dtype.as_str_name()
            ),
            format!("{} bytes", t.data.len()),
        ));
    }
    Ok((t, numel.unwrap_or(0)))
}

fn itemsize(dtype: DType) -> usize {
    match dtype {
        DType::DtypeFloat64 | DType::DtypeInt64 => 8,
        DType::DtypeFloat32 | DType::DtypeInt32 => 4,
        DType::DtypeUint8 | DType::DtypeBool | DType::DtypeUnspecified => 1,
    }
}

/// Checks that `shape` is `[rows, inner...]` (or `inner` alone when `single` allows one
/// row without the batch dimension) and returns the row count.
fn rows_of(field: &str, shape: &[i64], inner: &[usize], single: bool) -> Result<usize> {
    let expected = || {
        let dims: Vec<String> = std::iter::once("N".to_string())
            .chain(inner.iter().map(|d| d.to_string()))
            .collect();
        format!("shape [{}]", dims.join(", "))
    };
    let matches = |dims: &[i64]| {
        dims.len() == inner.len() && dims.iter().zip(inner).all(|(&a, &b)| a as usize == b)
    };
    if single && matches(shape) {
        return Ok(1);
    }
    match shape.split_first() {
        Some((&n, rest)) if matches(rest) => Ok(n as usize),
        _ => Err(DiceError::invalid(
            format!("{field}.shape"),
            expected(),
            format!("{shape:?}"),
        )),
    }
}

/// Decodes a float32 tensor of shape `[N, inner...]` into `(N, values)`, refusing NaN and
/// infinities.
pub fn f32_rows(
    field: &str,
    t: Option<&pb::Tensor>,
    inner: &[usize],
    single: bool,
) -> Result<(usize, Vec<f32>)> {
    let (t, _) = header(field, t, DType::DtypeFloat32)?;
    let rows = rows_of(field, &t.shape, inner, single)?;
    let values: Vec<f32> = t
        .data
        .chunks_exact(4)
        .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
        .collect();
    if let Some(i) = values.iter().position(|v| !v.is_finite()) {
        let per_row = inner.iter().product::<usize>().max(1);
        return Err(DiceError::invalid(
            format!("{field}[{}][{}]", i / per_row, i % per_row),
            "a finite value",
            values[i],
        ));
    }
    Ok((rows, values))
}

/// Decodes a bool tensor of shape `[n]`.
pub fn bools(field: &str, t: Option<&pb::Tensor>, n: usize) -> Result<Vec<bool>> {
    let (t, _) = header(field, t, DType::DtypeBool)?;
    let rows = rows_of(field, &t.shape, &[], false)?;
    expect_rows(field, rows, n)?;
    t.data
        .iter()
        .enumerate()
        .map(|(i, &b)| match b {
            0 => Ok(false),
            1 => Ok(true),
            _ => Err(DiceError::invalid(format!("{field}[{i}]"), "0 or 1", b)),
        })
        .collect()
}

/// Decodes an int64 tensor of shape `[n]` of non-negative values.
pub fn ids(field: &str, t: Option<&pb::Tensor>, n: usize) -> Result<Vec<u64>> {
    let (t, _) = header(field, t, DType::DtypeInt64)?;
    let rows = rows_of(field, &t.shape, &[], false)?;
    expect_rows(field, rows, n)?;
    t.data
        .chunks_exact(8)
        .enumerate()
        .map(|(i, b)| {
            let v = i64::from_le_bytes(b.try_into().expect("chunks of 8 bytes. This is a bug."));
            u64::try_from(v)
                .map_err(|_| DiceError::invalid(format!("{field}[{i}]"), "a non-negative id", v))
        })
        .collect()
}

/// Refuses a row count that disagrees with the rest of the request.
pub fn expect_rows(field: &str, rows: usize, n: usize) -> Result<()> {
    if rows != n {
        return Err(DiceError::invalid(
            format!("{field}.shape[0]"),
            format!("{n} rows (as in the other fields)"),
            rows,
        ));
    }
    Ok(())
}

/// A spec `[-1, dims...]` of float32 with optional per-element bounds.
pub fn spec(name: &str, dims: &[usize], bounds: Option<(&[f32], &[f32])>) -> pb::TensorSpec {
    pb::TensorSpec {
        name: name.into(),
        dtype: DType::DtypeFloat32 as i32,
        shape: std::iter::once(-1)
            .chain(dims.iter().map(|&d| d as i64))
            .collect(),
        low: bounds.map_or_else(Vec::new, |(lo, _)| lo.iter().map(|&v| v as f64).collect()),
        high: bounds.map_or_else(Vec::new, |(_, hi)| hi.iter().map(|&v| v as f64).collect()),
    }
}

/// A spec `[-1, H, W, C]` of uint8 for the images of camera `name`.
pub fn image_spec(name: &str, vision: &VisionConfig) -> pb::TensorSpec {
    let (side, ch) = (vision.image_size as i64, vision.channels as i64);
    pb::TensorSpec {
        name: name.into(),
        dtype: DType::DtypeUint8 as i32,
        shape: vec![-1, side, side, ch],
        low: vec![],
        high: vec![],
    }
}

/// The camera images of `rows` states in `map` (field `field`): per camera of
/// `vision.cameras`, in that order, its uint8 `[rows, H, W, C]` bytes (`[H, W, C]` allowed
/// when `single`), and no other key; none at all for an agent without cameras.
pub fn images(
    field: &str,
    map: Option<&pb::TensorMap>,
    vision: &VisionConfig,
    rows: usize,
    single: bool,
) -> Result<Vec<Vec<u8>>> {
    let tensors = map.map(|m| &m.tensors);
    let sent = tensors.map_or(0, |t| t.len());
    if !vision.enabled() {
        if sent > 0 {
            return Err(DiceError::invalid(
                field,
                "none (this agent has no vision.cameras)",
                format!("{sent} tensors"),
            ));
        }
        return Ok(vec![]);
    }
    if let Some(extra) = tensors.and_then(|t| t.keys().find(|k| !vision.cameras.contains(k))) {
        return Err(DiceError::invalid(
            format!("{field}[{extra}]"),
            format!("one of the cameras {:?}", vision.cameras),
            "another name",
        ));
    }
    let side = vision.image_size;
    vision
        .cameras
        .iter()
        .map(|cam| {
            let f = format!("{field}[{cam}]");
            let (t, _) = header(&f, tensors.and_then(|t| t.get(cam)), DType::DtypeUint8)?;
            let n = rows_of(&f, &t.shape, &[side, side, vision.channels], single)?;
            expect_rows(&f, n, rows)?;
            Ok(t.data.to_vec())
        })
        .collect()
}

/// Row `i` of each camera's images (`bytes` per image).
fn image_row(views: &[Vec<u8>], i: usize, bytes: usize) -> Vec<Vec<u8>> {
    views
        .iter()
        .map(|v| v[i * bytes..(i + 1) * bytes].to_vec())
        .collect()
}

/// The shapes incoming data must have for one agent.
#[derive(Debug, Clone, Copy)]
pub struct Dims {
    /// Observation size.
    pub obs: usize,
    /// Action size.
    pub act: usize,
    /// Chunk length.
    pub horizon: usize,
    /// Proposals per state the client must send (external prior), else 0.
    pub proposals: usize,
}

impl Dims {
    /// The shapes of `cfg`'s agent.
    pub fn of(cfg: &Config) -> Self {
        Self {
            obs: cfg.task.obs_dim,
            act: cfg.task.act_dim,
            horizon: cfg.task.horizon,
            proposals: cfg.client_proposals(),
        }
    }
}

/// Client proposals for `rows` states as rows of `z ‖ base` (`[rows * M * 2C]`): required
/// for an external prior, refused otherwise.
fn proposals(
    (noise_field, chunks_field): (&str, &str),
    (noise, chunks): (Option<&pb::Tensor>, Option<&pb::Tensor>),
    rows: usize,
    d: Dims,
) -> Result<Option<Vec<f32>>> {
    if d.proposals == 0 {
        if noise.is_some() || chunks.is_some() {
            let field = if noise.is_some() {
                noise_field
            } else {
                chunks_field
            };
            return Err(DiceError::invalid(
                field,
                "none (this agent's prior is server-side)",
                "a tensor",
            ));
        }
        return Ok(None);
    }
    let inner = [d.proposals, d.horizon, d.act];
    let (rz, z) = f32_rows(noise_field, noise, &inner, false)?;
    expect_rows(noise_field, rz, rows)?;
    let (rb, base) = f32_rows(chunks_field, chunks, &inner, false)?;
    expect_rows(chunks_field, rb, rows)?;
    let c = d.horizon * d.act;
    Ok(Some(
        z.chunks_exact(c)
            .zip(base.chunks_exact(c))
            .flat_map(|(z, b)| z.iter().chain(b).copied())
            .collect(),
    ))
}

/// A demonstration episode `[T+1, obs_dim]` / `[T, act_dim]` / `[T]` (plus proposals
/// `[T+1, M, h, A]` for an external prior, images `[T+1, H, W, C]` per camera of
/// `vision`), validated.
pub fn episode(
    field: &str,
    ep: Option<&pb::Episode>,
    d: Dims,
    vision: &VisionConfig,
) -> Result<Episode> {
    let ep = ep.ok_or_else(|| DiceError::invalid(field, "an episode", "none"))?;
    let f = |name: &str| format!("{field}.{name}");
    let (t, actions) = f32_rows(&f("actions"), ep.actions.as_ref(), &[d.act], false)?;
    if t == 0 {
        return Err(DiceError::invalid(
            f("actions.shape[0]"),
            "at least one step",
            0,
        ));
    }
    let (to, obs) = f32_rows(&f("obs"), ep.obs.as_ref(), &[d.obs], false)?;
    if to != t + 1 {
        return Err(DiceError::invalid(
            f("obs.shape[0]"),
            format!("T+1 = {} rows (s_0 .. s_T, T = {t} actions)", t + 1),
            to,
        ));
    }
    let (tr, rewards) = f32_rows(&f("rewards"), ep.rewards.as_ref(), &[], false)?;
    expect_rows(&f("rewards"), tr, t)?;
    let props = proposals(
        (&f("proposal_noise"), &f("proposal_chunks")),
        (ep.proposal_noise.as_ref(), ep.proposal_chunks.as_ref()),
        t + 1,
        d,
    )?;
    let images = images(&f("images"), ep.images.as_ref(), vision, t + 1, false)?;
    Ok(Episode {
        proposals: props,
        images,
        ..Episode::new(obs, actions, rewards, ep.terminated)
    })
}

/// The steps of a push, validated: every field has the same number of rows `N >= 1`
/// (images too, per camera of `vision`).
pub fn pushed_steps(
    req: &pb::PushTransitionsRequest,
    d: Dims,
    vision: &VisionConfig,
) -> Result<Vec<PushedStep>> {
    let (n, obs) = f32_rows("obs", req.obs.as_ref(), &[d.obs], false)?;
    if n == 0 {
        return Err(DiceError::invalid("obs.shape[0]", "at least one step", 0));
    }
    let (na, actions) = f32_rows("actions", req.actions.as_ref(), &[d.act], false)?;
    expect_rows("actions", na, n)?;
    let (nn, next_obs) = f32_rows("next_obs", req.next_obs.as_ref(), &[d.obs], false)?;
    expect_rows("next_obs", nn, n)?;
    let (nr, rewards) = f32_rows("rewards", req.rewards.as_ref(), &[], false)?;
    expect_rows("rewards", nr, n)?;
    let terminated = bools("terminated", req.terminated.as_ref(), n)?;
    let truncated = bools("truncated", req.truncated.as_ref(), n)?;
    let env_ids = ids("env_ids", req.env_ids.as_ref(), n)?;
    let ends = (0..n).filter(|&i| terminated[i] || truncated[i]).count();
    let props = proposals(
        ("proposal_noise", "proposal_chunks"),
        (req.proposal_noise.as_ref(), req.proposal_chunks.as_ref()),
        n,
        d,
    )?;
    let finals = proposals(
        ("final_proposal_noise", "final_proposal_chunks"),
        (
            req.final_proposal_noise.as_ref(),
            req.final_proposal_chunks.as_ref(),
        ),
        ends,
        Dims {
            proposals: if ends == 0 && req.final_proposal_noise.is_none() {
                0
            } else {
                d.proposals
            },
            ..d
        },
    )?;
    let views = images("images", req.images.as_ref(), vision, n, false)?;
    let final_views = if ends == 0 && req.final_images.is_none() {
        vec![]
    } else {
        images(
            "final_images",
            req.final_images.as_ref(),
            vision,
            ends,
            false,
        )?
    };
    let mut final_row = 0;
    let bytes = vision.image_bytes();
    let per = d.proposals * 2 * d.horizon * d.act;
    let mut final_rows = finals.as_deref().map(|f| f.chunks_exact(per.max(1)));
    Ok((0..n)
        .map(|i| PushedStep {
            env_id: env_ids[i],
            obs: obs[i * d.obs..(i + 1) * d.obs].to_vec(),
            action: actions[i * d.act..(i + 1) * d.act].to_vec(),
            reward: rewards[i],
            terminated: terminated[i],
            truncated: truncated[i],
            next_obs: next_obs[i * d.obs..(i + 1) * d.obs].to_vec(),
            proposals: props.as_ref().map(|p| p[i * per..(i + 1) * per].to_vec()),
            next_proposals: (terminated[i] || truncated[i])
                .then(|| {
                    final_rows
                        .as_mut()
                        .and_then(|r| r.next())
                        .map(<[f32]>::to_vec)
                })
                .flatten(),
            images: image_row(&views, i, bytes),
            next_images: if terminated[i] || truncated[i] {
                final_row += 1;
                image_row(&final_views, final_row - 1, bytes)
            } else {
                vec![]
            },
        })
        .collect())
}

/// Applies one log record through the live validation and ingestion path.
pub fn apply_record(handle: &AgentHandle, kind: u8, payload: &[u8]) -> Result<()> {
    let cfg = handle.config();
    match kind {
        KIND_PUSH => {
            let req = pb::PushTransitionsRequest::decode(payload)
                .map_err(|e| DiceError::invalid("log record", "a PushTransitionsRequest", e))?;
            let steps = pushed_steps(&req, Dims::of(&cfg), &cfg.vision)?;
            handle.push(&req.session, req.seq_no, &steps, None)?;
        }
        KIND_DEMOS => {
            let mut buf = payload;
            let mut episodes = Vec::new();
            while !buf.is_empty() {
                let ep = pb::Episode::decode_length_delimited(&mut buf)
                    .map_err(|e| DiceError::invalid("log record", "Episode messages", e))?;
                let field = format!("episodes[{}]", episodes.len());
                episodes.push(episode(&field, Some(&ep), Dims::of(&cfg), &cfg.vision)?);
            }
            handle.add_demos(episodes, None)?;
        }
        other => {
            return Err(DiceError::invalid(
                "log record kind",
                format!("{KIND_DEMOS} (demos) or {KIND_PUSH} (push)"),
                other,
            ))
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn message(r: Result<impl std::fmt::Debug>) -> String {
        r.expect_err("should be refused").to_string()
    }

    fn image_map(tensors: &[(&str, &[i64], DType)]) -> pb::TensorMap {
        pb::TensorMap {
            tensors: tensors
                .iter()
                .map(|&(name, shape, dtype)| {
                    let n: i64 = shape.iter().product();
                    let item = itemsize(dtype) as i64;
                    let t = pb::Tensor {
                        dtype: dtype as i32,
                        shape: shape.to_vec(),
                        data: (0..n * item).map(|i| i as u8).collect(),
                    };
                    (name.to_string(), t)
                })
                .collect(),
        }
    }

    #[test]
    fn images_decode_per_camera_and_name_what_is_wrong() {
        let vision = VisionConfig {
            cameras: vec!["front".into(), "wrist".into()],
            image_size: 4,
            ..Default::default()
        };
        let u8_ = DType::DtypeUint8;
        let ok = image_map(&[("wrist", &[2, 4, 4, 3], u8_), ("front", &[2, 4, 4, 3], u8_)]);
        let views = images("images", Some(&ok), &vision, 2, false).unwrap();
        assert_eq!(views.len(), 2);
        assert!(views.iter().all(|v| v.len() == 2 * 48));
        // Rows split per step, camera order kept.
        let rows = image_row(&views, 1, 48);
        assert_eq!(rows[0], views[0][48..]);
        // One state without its batch dimension, when the field allows it.
        let one = image_map(&[("front", &[4, 4, 3], u8_), ("wrist", &[1, 4, 4, 3], u8_)]);
        assert_eq!(
            images("images", Some(&one), &vision, 1, true)
                .unwrap()
                .len(),
            2
        );
        assert!(images("images", Some(&one), &vision, 1, false).is_err());
        for (map, want) in [
            (
                image_map(&[("front", &[2, 4, 4, 3], u8_)]),
                vec!["images[wrist]", "none"],
            ),
            (
                image_map(&[
                    ("front", &[2, 4, 4, 3], u8_),
                    ("wrist", &[2, 4, 4, 3], u8_),
                    ("side", &[2, 4, 4, 3], u8_),
                ]),
                vec!["images[side]", "front"],
            ),
            (
                image_map(&[
                    ("front", &[2, 4, 4, 3], DType::DtypeFloat32),
                    ("wrist", &[2, 4, 4, 3], u8_),
                ]),
                vec!["images[front].dtype", "DTYPE_UINT8"],
            ),
            (
                image_map(&[("front", &[2, 4, 4, 3], u8_), ("wrist", &[2, 3, 4, 4], u8_)]),
                vec!["images[wrist].shape", "[N, 4, 4, 3]"],
            ),
            (
                image_map(&[("front", &[3, 4, 4, 3], u8_), ("wrist", &[2, 4, 4, 3], u8_)]),
                vec!["images[front].shape[0]", "2 rows"],
            ),
        ] {
            let m = message(images("images", Some(&map), &vision, 2, false));
            assert!(want.iter().all(|w| m.contains(w)), "{m} lacks {want:?}");
        }
        assert!(message(images("images", None, &vision, 2, false)).contains("images[front]"));
        // An agent without cameras takes none.
        let none = VisionConfig::default();
        assert!(images("images", None, &none, 2, false).unwrap().is_empty());
        let m = message(images("images", Some(&ok), &none, 2, false));
        assert!(m.contains("no vision.cameras"), "{m}");
    }

    #[test]
    fn f32_rows_accepts_batch_and_single_rows() {
        let t = f32_tensor(&[1.0, 2.0, 3.0, 4.0], &[2, 2]);
        assert_eq!(
            f32_rows("obs", Some(&t), &[2], true).unwrap(),
            (2, vec![1.0, 2.0, 3.0, 4.0])
        );
        let t = f32_tensor(&[1.0, 2.0], &[2]);
        assert_eq!(f32_rows("obs", Some(&t), &[2], true).unwrap().0, 1);
        assert!(f32_rows("obs", Some(&t), &[2], false).is_err());
    }

    #[test]
    fn f32_rows_names_field_expected_and_actual() {
        let mut t = f32_tensor(&[1.0, 2.0, 3.0], &[1, 3]);
        let m = message(f32_rows("obs", Some(&t), &[2], true));
        assert!(
            m.contains("obs.shape") && m.contains("[N, 2]") && m.contains("[1, 3]"),
            "{m}"
        );
        t.dtype = DType::DtypeFloat64 as i32;
        let m = message(f32_rows("obs", Some(&t), &[3], true));
        assert!(
            m.contains("obs.dtype") && m.contains("DTYPE_FLOAT32") && m.contains("DTYPE_FLOAT64"),
            "{m}"
        );
        let mut t = f32_tensor(&[1.0, 2.0], &[1, 2]);
        t.data.pop();
        let m = message(f32_rows("obs", Some(&t), &[2], true));
        assert!(
            m.contains("obs.data") && m.contains("8 bytes") && m.contains("7 bytes"),
            "{m}"
        );
        let t = f32_tensor(&[1.0, f32::NAN, 0.0, f32::INFINITY], &[2, 2]);
        let m = message(f32_rows("obs", Some(&t), &[2], true));
        assert!(
            m.contains("obs[0][1]") && m.contains("finite") && m.contains("NaN"),
            "{m}"
        );
        assert!(message(f32_rows("obs", None, &[2], true)).contains("none"));
    }

    #[test]
    fn bools_and_ids_check_rows_and_values() {
        let t = pb::Tensor {
            dtype: DType::DtypeBool as i32,
            shape: vec![3],
            data: vec![0, 1, 0],
        };
        assert_eq!(
            bools("done", Some(&t), 3).unwrap(),
            vec![false, true, false]
        );
        assert!(message(bools("done", Some(&t), 2)).contains("done.shape[0]"));
        let t = pb::Tensor {
            dtype: DType::DtypeBool as i32,
            shape: vec![1],
            data: vec![2],
        };
        assert!(message(bools("done", Some(&t), 1)).contains("done[0]"));
        let t = i64_tensor(&[4, -1], &[2]);
        assert!(message(ids("env_ids", Some(&t), 2)).contains("env_ids[1]"));
        assert_eq!(
            ids("env_ids", Some(&i64_tensor(&[4, 7], &[2])), 2).unwrap(),
            vec![4, 7]
        );
    }
}

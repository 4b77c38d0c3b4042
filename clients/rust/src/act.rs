//! Typed act requests and replies: the tensor layout of `agent.proto` (`obs [S, obs_dim]`,
//! `chunks [S, horizon, act_dim]`, `q [S]`, `chosen [S]`) checked and decoded.

use crate::error::{ClientError, Result};
use crate::pb;
use crate::tensor::{f32_tensor, numel, to_f32, to_i64};

/// An `ActRequest` for `states` observation rows (`obs.len() / obs_dim` of them).
///
/// # Panics
/// If `obs_dim` is 0 or `obs.len()` is not a multiple of it (a bug of the caller).
pub fn act_request(
    agent_id: &str,
    obs: &[f32],
    obs_dim: usize,
    mode: pb::ActMode,
    seed: Option<u64>,
) -> pb::ActRequest {
    assert!(
        obs_dim > 0 && obs.len().is_multiple_of(obs_dim),
        "obs of {} values is not a whole number of rows of {obs_dim}",
        obs.len()
    );
    let rows = (obs.len() / obs_dim) as i64;
    pb::ActRequest {
        agent_id: agent_id.to_string(),
        obs: Some(f32_tensor(obs, &[rows, obs_dim as i64])),
        mode: mode as i32,
        seed,
        ..Default::default()
    }
}

/// A decoded `ActResponse`.
#[derive(Debug, Clone, PartialEq)]
pub struct ActOutcome {
    /// Echo of the request id.
    pub request_id: String,
    /// Raw chunks to execute, `[states, horizon, act_dim]` in C order.
    pub chunks: Vec<f32>,
    /// Observation rows answered (S).
    pub states: usize,
    /// Steps per chunk.
    pub horizon: usize,
    /// Action dimension.
    pub act_dim: usize,
    /// Reduced Q of each chosen chunk, `[states]`.
    pub q: Vec<f32>,
    /// Index of the chosen candidate per state, `[states]`.
    pub chosen: Vec<i64>,
    /// With `return_candidates`: every candidate, `[states, num_candidates, horizon, act_dim]`.
    pub candidates: Option<Vec<f32>>,
    /// Candidates per state in `candidates` (0 without them).
    pub num_candidates: usize,
    /// With `return_candidates`: per-head Q, `[heads, states, num_candidates]`.
    pub q_heads: Option<Vec<f32>>,
    /// The weights that produced this reply.
    pub policy_version: u64,
    /// Where the time went (zeros when the server sent none).
    pub timings: pb::ActTimings,
}

impl ActOutcome {
    /// The chunk of state `i`, `[horizon * act_dim]`.
    ///
    /// # Panics
    /// If `i >= self.states`.
    pub fn chunk(&self, i: usize) -> &[f32] {
        let w = self.horizon * self.act_dim;
        &self.chunks[i * w..(i + 1) * w]
    }
}

/// Observation rows of a request: `[S, obs_dim]` gives S, `[obs_dim]` gives 1.
pub(crate) fn request_states(req: &pb::ActRequest) -> Result<usize> {
    let obs = req
        .obs
        .as_ref()
        .ok_or_else(|| ClientError::InvalidInput("ActRequest.obs is missing".into()))?;
    match obs.shape.as_slice() {
        [_] => Ok(1),
        [s, _] => usize::try_from(*s).map_err(|_| {
            ClientError::InvalidInput(format!("ActRequest.obs shape {:?}", obs.shape))
        }),
        // Let the server name what is wrong with other ranks.
        _ => Ok(0),
    }
}

/// Dims of `shape` as usize, or a contract error naming `field`.
fn dims(field: &str, shape: &[i64], rank: usize) -> Result<Vec<usize>> {
    numel(shape).map_err(ClientError::tensor(field))?;
    if shape.len() != rank {
        return Err(ClientError::bad_reply(
            "Act",
            format!("{field}: expected {rank} dimensions, got shape {shape:?}"),
        ));
    }
    // numel succeeded, so every dim is >= 0.
    Ok(shape.iter().map(|&d| d as usize).collect())
}

/// A required tensor of the reply.
fn required<'a>(field: &str, t: &'a Option<pb::Tensor>) -> Result<&'a pb::Tensor> {
    t.as_ref()
        .ok_or_else(|| ClientError::bad_reply("Act", format!("{field} is missing")))
}

/// Checks `shape == want` for `field`.
fn expect_shape(field: &str, got: &[usize], want: &[usize]) -> Result<()> {
    if got != want {
        return Err(ClientError::bad_reply(
            "Act",
            format!("{field}: expected shape {want:?}, got {got:?}"),
        ));
    }
    Ok(())
}

/// Decodes and checks a reply to a request for `states` rows (0: take the reply's count).
pub(crate) fn parse_act(resp: pb::ActResponse, states: usize) -> Result<ActOutcome> {
    let chunks_t = required("ActResponse.chunks", &resp.chunks)?;
    let cd = dims("ActResponse.chunks", &chunks_t.shape, 3)?;
    let (s, h, a) = (cd[0], cd[1], cd[2]);
    if states != 0 && s != states {
        return Err(ClientError::bad_reply(
            "Act",
            format!("ActResponse.chunks: expected {states} states, got shape {cd:?}"),
        ));
    }
    let chunks = to_f32(chunks_t).map_err(ClientError::tensor("ActResponse.chunks"))?;
    let q_t = required("ActResponse.q", &resp.q)?;
    expect_shape(
        "ActResponse.q",
        &dims("ActResponse.q", &q_t.shape, 1)?,
        &[s],
    )?;
    let q = to_f32(q_t).map_err(ClientError::tensor("ActResponse.q"))?;
    let chosen_t = required("ActResponse.chosen", &resp.chosen)?;
    expect_shape(
        "ActResponse.chosen",
        &dims("ActResponse.chosen", &chosen_t.shape, 1)?,
        &[s],
    )?;
    let chosen = to_i64(chosen_t).map_err(ClientError::tensor("ActResponse.chosen"))?;
    if let Some(bad) = chosen.iter().find(|&&c| c < 0) {
        return Err(ClientError::bad_reply(
            "Act",
            format!("ActResponse.chosen: negative index {bad}"),
        ));
    }
    let (candidates, num_candidates) = match &resp.candidates {
        Some(t) if !t.shape.is_empty() || !t.data.is_empty() => {
            let d = dims("ActResponse.candidates", &t.shape, 4)?;
            expect_shape("ActResponse.candidates", &d, &[s, d[1], h, a])?;
            let v = to_f32(t).map_err(ClientError::tensor("ActResponse.candidates"))?;
            (Some(v), d[1])
        }
        _ => (None, 0),
    };
    let q_heads = match &resp.q_heads {
        Some(t) if !t.shape.is_empty() || !t.data.is_empty() => {
            let d = dims("ActResponse.q_heads", &t.shape, 3)?;
            expect_shape("ActResponse.q_heads", &d, &[d[0], s, num_candidates])?;
            Some(to_f32(t).map_err(ClientError::tensor("ActResponse.q_heads"))?)
        }
        _ => None,
    };
    Ok(ActOutcome {
        request_id: resp.request_id,
        chunks,
        states: s,
        horizon: h,
        act_dim: a,
        q,
        chosen,
        candidates,
        num_candidates,
        q_heads,
        policy_version: resp.policy_version,
        timings: resp.timings.unwrap_or_default(),
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::tensor::i64_tensor;

    fn reply(s: usize, h: usize, a: usize) -> pb::ActResponse {
        let n = s * h * a;
        pb::ActResponse {
            request_id: "r".into(),
            chunks: Some(f32_tensor(
                &(0..n).map(|i| i as f32).collect::<Vec<_>>(),
                &[s as i64, h as i64, a as i64],
            )),
            q: Some(f32_tensor(&vec![0.5; s], &[s as i64])),
            chosen: Some(i64_tensor(&vec![1; s], &[s as i64])),
            policy_version: 3,
            ..Default::default()
        }
    }

    #[test]
    fn parses_chunks_and_slices_per_state() {
        let out = parse_act(reply(2, 4, 2), 2).unwrap();
        assert_eq!((out.states, out.horizon, out.act_dim), (2, 4, 2));
        assert_eq!(
            out.chunk(1),
            &[8.0, 9.0, 10.0, 11.0, 12.0, 13.0, 14.0, 15.0]
        );
        assert_eq!(out.chosen, vec![1, 1]);
        assert_eq!(out.policy_version, 3);
        assert!(out.candidates.is_none());
    }

    #[test]
    fn state_count_mismatch_is_a_bad_reply() {
        let err = parse_act(reply(2, 4, 2), 3).unwrap_err();
        assert!(err.to_string().contains("expected 3 states"), "{err}");
    }

    #[test]
    fn missing_q_is_a_bad_reply() {
        let mut r = reply(1, 4, 2);
        r.q = None;
        let err = parse_act(r, 1).unwrap_err();
        assert!(
            err.to_string().contains("ActResponse.q is missing"),
            "{err}"
        );
    }

    #[test]
    fn request_builder_shapes_rows() {
        let req = act_request("a", &[0.0; 12], 6, pb::ActMode::BestOfN, Some(7));
        assert_eq!(req.obs.as_ref().unwrap().shape, vec![2, 6]);
        assert_eq!(request_states(&req).unwrap(), 2);
        assert_eq!(req.seed, Some(7));
    }
}

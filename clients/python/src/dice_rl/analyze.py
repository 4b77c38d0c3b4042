r"""`dice-rl analyze`: will this prior finetune? Coverage, BadEnt, sharpening, contraction.

The finetunability analyses of the DICE-RL paper (its section on pretraining choices) and
its contraction analysis, measured on an agent of a dice server. Definitions, as
implemented:

- **Anchors** are demonstration states: every `anchor_every`-th state `s_t` (t = 0,
  anchor_every, ...) of every demonstration, each demo first cut at its first positive
  reward when the agent's `replay.demos_end_at_success` is set (as the server does for BC
  and the demo buffer); when there are more than `max_anchors` of them, `max_anchors` are
  drawn without replacement with `np.random.default_rng([seed, 0])` and kept in demo order.
- **G_hat(s_t)**, the discounted Monte-Carlo return the server stores with every demo row
  (`replay::mc_returns`, docs/ALGORITHM.md 3.2), with the agent's chunk discounting:
  `R_t = sum_{k=t}^{min(t+h,T)-1} r_k` (undiscounted over the chunk), then
  `G_hat(s_t) = sum_{j>=0, t+jh<T} gamma^j R_{t+jh}`, `gamma = learner.gamma` per chunk and
  `h = task.horizon`, read from the agent's resolved config (`describe().config_toml`).
- **Latents**: `z ~ N(0, I)` of shape [S, K, h, A], drawn with
  `np.random.default_rng([seed, 1])`; the same latents give the prior's samples
  (`act(mode="prior_only", noise=z)`, one latent per row, every anchor repeated K times)
  and the finetuned policy's (`mode="residual"`: prior plus residual from the same latent).
- **Q** is the response's `q`: the agent's reduced critic value of each returned chunk,
  i.e. `learner.reduction` over the E heads of `q_heads` (`"min"`, the default: the min
  over all heads; `"mean"`; `"random_pair"` acts with the fixed pair (0, 1)), exactly the
  score best-of-N ranks candidates by (docs/ALGORITHM.md 2.3 and 5.1). `reduce_heads` does
  the same from `q_heads`.
- **Good indicator**: `I_good(s, z) = [Q(s, pi_pre(s, z)) >= alpha * G_hat(s)]`. `alpha`
  (default 0.9, >= 0) is how close to the demonstrated return a prior sample must be
  valued to count as good: 0 counts every sample with a non-negative Q, a large alpha
  none. **GoodCov** is the mean of `I_good` over anchors and their K latents, **BadCov**
  `1 - GoodCov`.
- **BadEnt**: per anchor, the prior chunks with `Q < alpha * G_hat(s)`, flattened to h*A
  values in the agent's normalised action space (min-max to [-1, 1] with the per-coordinate
  bounds the server fitted on the demos, `describe().chunk_spec.low/high`; a coordinate of
  range < 1e-6 maps to 0, as the server's normaliser does; when the spec carries no bounds,
  the min / max of the given demos' actions, which is what the server fits, are used and
  the JSON says so), then `histogram_entropy`: per coordinate the plug-in entropy (nats) of
  a 50-bin histogram over [-1, 1] (values outside are clipped to the edge bins), averaged
  over the h*A coordinates; then averaged over anchors. Anchors with fewer than 2 bad
  samples are skipped; the number used is reported. Its maximum is log(50) = 3.91.
- **Sharpening**, per anchor: `DeltaV = mean_k Q(finetuned) - mean_k Q(prior)` and
  `DeltaH = H(finetuned samples) - H(prior samples)` (`histogram_entropy` of all K samples
  of each), with their Pearson correlation (None when either is constant, e.g. a residual
  still at zero). A contracting finetune shows DeltaV > 0 with DeltaH < 0.

**Checkpoint sweep** (rollouts, not a critic). `SelectPrior` swaps an agent's prior only
before any env or gradient step, and only in the server process that pretrained it: a
trained critic (the one a checkpoint of a finetuned run carries) can never score another
prior checkpoint, and a freshly pretrained agent's critic is untrained. So the sweep scores
each pretraining checkpoint of a fresh agent with rollouts, the estimator the paper allows
("estimated with rollouts or with a trained critic"): the anchors are env initial states
(reset seeds `reset_seed + i`, apart from `finetune`'s evaluation and selection seeds), and
from each, `rollouts` prior-only episodes (latents from act seeds `seed + j`, the same for
every checkpoint). GoodCov is the fraction of reset seeds where at least one rollout
succeeds, BadCov its complement; BadEnt the entropy (as above) of the first chunks of the
failed rollouts of each reset seed, over the seeds with at least 2 failures. The agent's
prior is restored afterwards (found by comparing the prior's chunks on fixed latents).

**Contraction** (rollouts on a robosuite task, `contraction`): does a policy bring nearby
starts together?

- **Pairs of starts**: pair i (i < `pairs`) starts at s_0 = `reset(seed=reset_seed + i)`
  (`RESET_SEED + i` by default, apart from `finetune`'s seeds 1,000,000 + i and
  2,000,000 + i) and at s'_0, the same reset perturbed (`reset_perturbed`): `N(0, delta^2)`
  noise (default `delta` 0.01), drawn with `np.random.default_rng([seed, 4, i])`, added to
  every arm joint of the robot's `init_qpos` for that reset (rad; robosuite's own joint
  noise from the seed comes on top, and its controllers start there) and to the x, y (m)
  and the yaw about world z (rad) of every free joint (the objects), inside robosuite's
  reset, before it forwards the simulator and reads the observations. The objects'
  heights and other rotations, the gripper fingers and all velocities are kept.
- **Same randomness**: each policy runs from s_0 and from s'_0 for up to `steps` env steps
  (default: the task's horizon). `prior` (act mode `prior_only`), `finetuned` (`best_of_n`,
  the evaluation mode, K = `act.k`) and `residual` act on latents `z ~ N(0, I)` of shape
  [ceil(steps / h), K, h, A] from `np.random.default_rng([seed, 3, i])`: act call j (at
  step j*h) of both rollouts gets `z[j]` (all K candidates for best-of-N, the first one
  otherwise), each chunk clipped to the action space. `expert` is the task's scripted
  expert (`tasks.make_expert`) with noise std `expert_noise` (default 0: the clean
  expert), its noise seeded `reset_seed + i` in both rollouts.
- **c(t)** `= |n(s_t) - n(s'_t)|^2 / |n(s_0) - n(s'_0)|^2` on the env's observation vectors,
  for t = 0 .. T, T = `steps` or the step at which the first of the two episodes ends
  (success or time limit); c(0) = 1. `n` is the identity (`"raw"`: the agent reports no
  observation bounds, and its policies see raw observations) unless the agent reports
  bounds (`"obs_spec"`) or `bounds="demos"` asks for the demos' per-coordinate min / max;
  then `n(x) = 2 (x - lo) / (hi - lo) - 1`, a coordinate of range < 1e-6 mapping to 0. A
  pair whose starts are at distance 0 is skipped (and listed). Per policy and t, over the
  pairs whose curve reaches t: their count, mean, median and quartiles. c(t) < 1: the
  policy contracts.

Files under OUT: `analysis.json` (every number, the settings, which estimator),
`sharpening.png` (DeltaV vs DeltaH), with a sweep `sweep.png` (GoodCov / BadCov bars and
BadEnt per checkpoint), and with the contraction `contraction.png` (median c(t) per policy,
log scale, interquartile band). Same agent, demos, env and seed: the same JSON.

Example:
    .. code-block:: console

        $ dice-rl analyze --run runs/lift-40k-s0          # a finetuned run's last checkpoint
        $ dice-rl analyze --server 127.0.0.1:50051 --agent fresh --demos demos.pb \
              --checkpoints 1000,2000,3000 --task robosuite/lift --out analysis
        $ dice-rl analyze --run runs/lift-40k-s0 --no-critic --contraction-pairs 16

    >>> import numpy as np
    >>> round(histogram_entropy(np.array([[-1.0], [1.0]])), 4)  # two bins, half each
    0.6931
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import tempfile
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
from tqdm.auto import tqdm

from dice_rl._proto.dice.v1 import agent_pb2
from dice_rl.client import ActMode, ActResult, Agent
from dice_rl.credentials import Credentials
from dice_rl.demos import Episode, load_episodes
from dice_rl.errors import FailedPreconditionError, NotFoundError

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover - Python 3.10
    import tomli as tomllib

__all__ = [
    "ALPHA",
    "BINS",
    "BOUNDS",
    "CONTRACTION_DELTA",
    "CONTRACTION_POLICIES",
    "POLICY_MODES",
    "RESET_SEED",
    "Anchors",
    "PolicySamples",
    "action_bounds",
    "add_arguments",
    "agent_config",
    "analyze",
    "bad_entropy",
    "chunk_rewards",
    "contraction",
    "contraction_curve",
    "critic_metrics",
    "good_indicator",
    "histogram_entropy",
    "kept_steps",
    "mc_returns",
    "normalize_chunks",
    "normalize_obs",
    "observation_bounds",
    "plot_contraction",
    "plot_sharpening",
    "plot_sweep",
    "policy_samples",
    "reduce_heads",
    "reset_perturbed",
    "run",
    "select_anchors",
    "sharpening",
    "squared_distances",
    "summarize_curves",
    "sweep_checkpoints",
]

ALPHA = 0.9
"""Default `alpha` of the good indicator `Q >= alpha * G_hat`."""
BINS = 50
"""Histogram bins per coordinate over [-1, 1] for the entropies."""
RESET_SEED = 3_000_000
"""Sweep reset seed i is RESET_SEED + i (apart from finetune's EVAL_SEED and SELECT_SEED)."""
MIN_RANGE = 1e-6
"""Below this range an action coordinate is constant (normalised to 0), as on the server."""

Array = npt.NDArray[Any]


# -- validation ---------------------------------------------------------------------


def _check_number(value: float, name: str, *, positive: bool = False) -> float:
    """`value` as a float: a finite number >= 0 (> 0 with `positive`), else ValueError."""
    bound = "> 0" if positive else ">= 0"
    if isinstance(value, bool) or not isinstance(value, (int, float, np.floating, np.integer)):
        raise ValueError(f"{name}: expected a number {bound}, got {value!r}")
    if not math.isfinite(float(value)) or value < 0 or (positive and value == 0):
        raise ValueError(f"{name}: expected a finite number {bound}, got {value!r}")
    return float(value)


def _check_int(value: int, name: str, low: int = 1) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < low:
        raise ValueError(f"{name}: expected an integer >= {low}, got {value!r}")
    return int(value)


# -- pure helpers -------------------------------------------------------------------


def chunk_rewards(rewards: npt.ArrayLike, h: int) -> npt.NDArray[np.float64]:
    """`R_t = sum_{k=t}^{min(t+h,T)-1} r_k` for every t (the server's `replay::chunk_rewards`).

    Example:
        >>> chunk_rewards([0, 0, 1], 2).tolist()
        [0.0, 1.0, 1.0]
    """
    r = np.asarray(rewards, dtype=np.float64).ravel()
    prefix = np.concatenate([[0.0], np.cumsum(r)])
    t = np.arange(len(r))
    return prefix[np.minimum(t + h, len(r))] - prefix[t]


def mc_returns(rewards: npt.ArrayLike, h: int, gamma: float) -> npt.NDArray[np.float64]:
    """`G_hat(s_t) = sum_{j>=0, t+jh<T} gamma^j R_{t+jh}` (the server's `replay::mc_returns`).

    Args:
        rewards: Per-step rewards r_0 .. r_{T-1} of one episode.
        h: Chunk length (`task.horizon`).
        gamma: Discount per chunk (`learner.gamma`).

    Example:
        >>> mc_returns([0, 0, 0, 1], 2, 0.5).tolist()  # R = [0, 0, 1, 1]
        [0.5, 0.5, 1.0, 1.0]
    """
    big_r = chunk_rewards(rewards, h)
    g = np.zeros_like(big_r)
    for t in range(len(big_r) - 1, -1, -1):
        g[t] = big_r[t] + (gamma * g[t + h] if t + h < len(big_r) else 0.0)
    return g


def _cut_at_first_reward(ep: Episode) -> Episode:
    """The episode cut at its first positive reward, that step terminal.

    The server's `Episode::ended_at_first_reward` (`replay.demos_end_at_success`).
    """
    hits = np.flatnonzero(ep.rewards > 0)
    if len(hits) == 0:
        return ep
    stop = int(hits[0])
    return Episode(ep.obs[: stop + 2], ep.actions[: stop + 1], ep.rewards[: stop + 1], True)


def histogram_entropy(
    samples: npt.ArrayLike, bins: int = BINS, low: float = -1.0, high: float = 1.0
) -> float:
    """Mean over coordinates of the plug-in entropy (nats) of a `bins`-bin histogram.

    Per column of `samples` [N, D]: counts `n_b` in `bins` equal bins over [low, high]
    (numpy's `histogram` bins; values outside are clipped into the edge bins), `p_b = n_b /
    N`, `H = -sum_b p_b log p_b`; the result is the mean of the D values. Identical samples
    give 0, samples spread evenly over the bins log(bins).

    Args:
        samples: [N, D] (a 1-D array is one column), N >= 1.
        bins: Bins per coordinate.
        low: Lower edge.
        high: Upper edge.
    """
    x = np.asarray(samples, dtype=np.float64)
    if x.ndim == 1:
        x = x[:, None]
    x = x.reshape(len(x), -1)
    if len(x) == 0:
        raise ValueError("samples: expected at least one row, got 0")
    edges = np.linspace(low, high, bins + 1)
    idx = np.clip(np.searchsorted(edges, np.clip(x, low, high), side="right") - 1, 0, bins - 1)
    n, d = x.shape
    counts = np.zeros((d, bins))
    np.add.at(counts, (np.broadcast_to(np.arange(d), (n, d)), idx), 1.0)
    p = counts / n
    with np.errstate(divide="ignore", invalid="ignore"):
        h = -np.where(p > 0, p * np.log(p), 0.0).sum(axis=1)
    return float(h.mean())


def normalize_chunks(chunks: npt.ArrayLike, low: npt.ArrayLike, high: npt.ArrayLike) -> Array:
    """Raw chunks [..., h, A] in the agent's normalised space: `2 (x - lo) / (hi - lo) - 1`.

    `low` / `high` are per-step bounds [A] or per-chunk bounds [h*A] / [h, A]; a coordinate
    whose range is below 1e-6 maps to 0 (as the server's normaliser).
    """
    x = np.asarray(chunks, dtype=np.float64)
    lo = np.asarray(low, dtype=np.float64)
    hi = np.asarray(high, dtype=np.float64)
    if lo.ndim == 1 and lo.size != x.shape[-1]:
        lo, hi = lo.reshape(x.shape[-2:]), hi.reshape(x.shape[-2:])
    rng = hi - lo
    safe = np.where(rng < MIN_RANGE, 1.0, rng)
    return np.where(rng < MIN_RANGE, 0.0, 2.0 * (x - lo) / safe - 1.0)


def reduce_heads(q_heads: npt.ArrayLike, reduction: str) -> Array:
    """The act-time reduction of per-head Q [E, ...] over heads (`learner.reduction`).

    `"min"`: min over all heads; `"mean"`: the mean; `"random_pair"`: the min of heads 0 and
    1 (the fixed pair acting uses).
    """
    q = np.asarray(q_heads, dtype=np.float64)
    if reduction == "min":
        return q.min(axis=0)
    if reduction == "mean":
        return q.mean(axis=0)
    if reduction == "random_pair":
        return np.minimum(q[0], q[min(1, len(q) - 1)])
    raise ValueError(f"reduction: expected 'min', 'mean' or 'random_pair', got {reduction!r}")


def good_indicator(q: npt.ArrayLike, g_hat: npt.ArrayLike, alpha: float) -> npt.NDArray[np.bool_]:
    """`I_good = [Q >= alpha * G_hat]` for Q [S, K] and G_hat [S].

    Example:
        >>> good_indicator([[0.5, 0.9]], [1.0], 0.9).tolist()
        [[False, True]]
    """
    alpha = _check_number(alpha, "alpha")
    qa = np.asarray(q, dtype=np.float64)
    g = np.asarray(g_hat, dtype=np.float64).reshape(-1, *([1] * (qa.ndim - 1)))
    return qa >= alpha * g


def bad_entropy(
    chunks: npt.ArrayLike, bad: npt.ArrayLike, bins: int = BINS, min_bad: int = 2
) -> tuple[float | None, list[float | None]]:
    """BadEnt: the mean over anchors of `histogram_entropy` of each anchor's bad samples.

    Args:
        chunks: Normalised chunks [S, K, ...] (flattened per sample).
        bad: Which samples are bad, bool [S, K].
        bins: Histogram bins.
        min_bad: Anchors with fewer bad samples are skipped.

    Returns:
        `(mean over the anchors used, or None when none is; per-anchor entropy, None where
        skipped)`.
    """
    x = np.asarray(chunks, dtype=np.float64)
    mask = np.asarray(bad, dtype=bool)
    x = x.reshape(x.shape[0], x.shape[1], -1)
    per: list[float | None] = []
    for s in range(x.shape[0]):
        rows = x[s][mask[s]]
        per.append(histogram_entropy(rows, bins) if len(rows) >= min_bad else None)
    used = [v for v in per if v is not None]
    return (float(np.mean(used)) if used else None), per


def _pearson(a: Sequence[float], b: Sequence[float]) -> float | None:
    x, y = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    if len(x) < 2 or np.ptp(x) == 0 or np.ptp(y) == 0:
        return None
    return float(np.corrcoef(x, y)[0, 1])


def _clean(value: Any) -> Any:
    """JSON-safe: NaN / inf -> None, numpy scalars -> Python, recursively."""
    if isinstance(value, Mapping):
        return {str(k): _clean(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_clean(v) for v in value]
    if isinstance(value, np.generic):
        value = value.item()
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


# -- the agent ----------------------------------------------------------------------


def agent_config(agent: Agent) -> dict[str, Any]:
    """The agent's resolved config (`describe().config_toml`, parsed with tomllib)."""
    return tomllib.loads(agent.describe().config_toml)


def action_bounds(
    info: agent_pb2.AgentInfo, demos: Sequence[Episode] = ()
) -> tuple[Array, Array, str]:
    """Per-coordinate bounds [h*A] of the agent's normalised action space, and their source.

    `info.chunk_spec.low/high` (the demo action bounds the server fitted, per step repeated
    over the chunk) when set: source `"chunk_spec"`; otherwise the min / max of the demos'
    actions (what the server fits), repeated h times: `"demos"`.

    Raises:
        ValueError: Neither is available.
    """
    h, a = int(info.chunk_spec.shape[-2]), int(info.chunk_spec.shape[-1])
    spec = info.chunk_spec
    if len(spec.low) == h * a and len(spec.high) == h * a:
        return np.asarray(spec.low, np.float64), np.asarray(spec.high, np.float64), "chunk_spec"
    if demos:
        acts = np.concatenate([np.asarray(ep.actions, np.float64).reshape(-1, a) for ep in demos])
        return np.tile(acts.min(0), h), np.tile(acts.max(0), h), "demos"
    raise ValueError(
        "action bounds: the agent's chunk_spec has none (not pretrained?) and no demos were given"
    )


@dataclass(frozen=True)
class Anchors:
    """Demonstration states to analyse.

    Attributes:
        obs: Raw observations [S, obs_dim].
        episode: Demo index of each anchor [S].
        t: Step of each anchor in its (cut) demo [S].
        g_hat: `G_hat(s_t)` [S].
        candidates: States eligible before the cap.
    """

    obs: npt.NDArray[np.float32]
    episode: npt.NDArray[np.int64]
    t: npt.NDArray[np.int64]
    g_hat: npt.NDArray[np.float64]
    candidates: int

    def __len__(self) -> int:
        return len(self.t)


def select_anchors(
    demos: Sequence[Episode],
    *,
    h: int,
    gamma: float,
    every: int = 5,
    max_anchors: int = 128,
    seed: int = 0,
    end_at_success: bool = True,
) -> Anchors:
    """Every `every`-th state of every demo, with its `mc_returns` value.

    Each demo is first cut at its first reward with `end_at_success`; when there are more
    than `max_anchors` states, `max_anchors` are drawn with `default_rng([seed, 0])`.
    """
    every, max_anchors = _check_int(every, "anchor_every"), _check_int(max_anchors, "anchors")
    if not demos:
        raise ValueError("demos: expected at least one demonstration episode, got none")
    obs, eps, ts, gs = [], [], [], []
    for i, raw in enumerate(demos):
        ep = _cut_at_first_reward(raw) if end_at_success else raw
        g = mc_returns(ep.rewards, h, gamma)
        for t in range(0, len(ep), every):
            obs.append(ep.obs[t])
            eps.append(i)
            ts.append(t)
            gs.append(g[t])
    n = len(ts)
    if n == 0:
        raise ValueError("demos: no states (every episode is empty)")
    keep = np.arange(n)
    if n > max_anchors:
        keep = np.sort(np.random.default_rng([seed, 0]).choice(n, max_anchors, replace=False))
    return Anchors(
        obs=np.asarray(obs, np.float32)[keep],
        episode=np.asarray(eps, np.int64)[keep],
        t=np.asarray(ts, np.int64)[keep],
        g_hat=np.asarray(gs, np.float64)[keep],
        candidates=n,
    )


@dataclass(frozen=True)
class PolicySamples:
    """K samples per state of one act mode, from given latents.

    Attributes:
        chunks: Raw chunks [S, K, h, A].
        q: Reduced Q [S, K] (the response's `q`).
        q_heads: Per-head Q [E, S, K].
    """

    chunks: npt.NDArray[np.float32]
    q: npt.NDArray[np.float64]
    q_heads: npt.NDArray[np.float64]


def policy_samples(
    agent: Agent,
    obs: npt.ArrayLike,
    noise: npt.ArrayLike,
    mode: ActMode,
    *,
    batch_rows: int = 1024,
    progress: bool = False,
) -> PolicySamples:
    """The chunks and Q of `mode` ("prior_only" or "residual") for latents `noise` [S, K, h, A].

    Each state is repeated K times and acted on with one latent per row
    (`act(obs_rep, mode=mode, noise=z [S*K, 1, h, A], return_candidates=True)`), in
    requests of at most `batch_rows` rows.
    """
    batch_rows = _check_int(batch_rows, "batch_rows")
    o = np.asarray(obs, dtype=np.float32)
    z = np.asarray(noise, dtype=np.float32)
    s, k = z.shape[:2]
    rows = np.repeat(o, k, axis=0)
    flat = z.reshape(s * k, 1, *z.shape[2:])
    chunks, q, heads = [], [], []
    starts = range(0, s * k, batch_rows)
    for i in tqdm(starts, desc=f"act {mode}", unit="batch", disable=not progress, leave=False):
        r: ActResult = agent.act(
            rows[i : i + batch_rows], mode=mode, noise=flat[i : i + batch_rows],
            return_candidates=True,
        )  # fmt: skip
        chunks.append(np.asarray(r.chunks, np.float32))
        q.append(np.asarray(r.q, np.float64))
        assert r.q_heads is not None
        heads.append(np.asarray(r.q_heads, np.float64)[:, :, 0])
    return PolicySamples(
        chunks=np.concatenate(chunks).reshape(s, k, *z.shape[2:]),
        q=np.concatenate(q).reshape(s, k),
        q_heads=np.concatenate(heads, axis=1).reshape(-1, s, k),
    )


def critic_metrics(
    prior: PolicySamples,
    g_hat: npt.ArrayLike,
    low: npt.ArrayLike,
    high: npt.ArrayLike,
    alpha: float = ALPHA,
    bins: int = BINS,
) -> dict[str, Any]:
    """GoodCov, BadCov and BadEnt of prior samples scored by the critic.

    Returns:
        `good_cov`, `bad_cov`, `bad_ent` (None when no anchor has 2 bad samples),
        `bad_ent_anchors` (anchors used), `anchors`, `samples`, and per anchor
        `good_frac` and `bad_ent`.
    """
    good = good_indicator(prior.q, g_hat, alpha)
    norm = normalize_chunks(prior.chunks, low, high)
    ent, per = bad_entropy(norm, ~good, bins)
    good_cov = float(good.mean())
    return {
        "good_cov": good_cov,
        "bad_cov": 1.0 - good_cov,
        "bad_ent": ent,
        "bad_ent_anchors": sum(v is not None for v in per),
        "anchors": int(good.shape[0]),
        "samples": int(good.size),
        "per_anchor_good_frac": good.mean(axis=1).tolist(),
        "per_anchor_bad_ent": per,
    }


def sharpening(
    prior: PolicySamples,
    finetuned: PolicySamples,
    low: npt.ArrayLike,
    high: npt.ArrayLike,
    bins: int = BINS,
) -> dict[str, Any]:
    """Per anchor DeltaV (mean Q, finetuned - prior) and DeltaH (entropy, finetuned - prior).

    Returns:
        `correlation` (Pearson of DeltaV and DeltaH; None when either is constant) and
        `anchors`: one record per anchor with `delta_v`, `delta_h`, `v_prior`,
        `v_finetuned`, `h_prior`, `h_finetuned`.
    """
    p_norm = normalize_chunks(prior.chunks, low, high)
    f_norm = normalize_chunks(finetuned.chunks, low, high)
    s, k = prior.q.shape
    records = []
    for i in range(s):
        vp, vf = float(prior.q[i].mean()), float(finetuned.q[i].mean())
        hp = histogram_entropy(p_norm[i].reshape(k, -1), bins)
        hf = histogram_entropy(f_norm[i].reshape(k, -1), bins)
        records.append({
            "delta_v": vf - vp, "delta_h": hf - hp, "v_prior": vp, "v_finetuned": vf,
            "h_prior": hp, "h_finetuned": hf,
        })  # fmt: skip
    corr = _pearson([r["delta_v"] for r in records], [r["delta_h"] for r in records])
    return {"correlation": corr, "anchors": records}


# -- the rollout sweep --------------------------------------------------------------


class _FirstChunks:
    """An `Agent` proxy that keeps the chunks of the first act call after `arm()`.

    That is a `VectorRunner`'s first call after a reset: every env's first chunk, in env
    order.
    """

    def __init__(self, agent: Agent) -> None:
        self._agent = agent
        self._armed = False
        self.first: Array | None = None

    def arm(self) -> None:
        self._armed, self.first = True, None

    def act(self, obs: npt.ArrayLike, **kwargs: Any) -> ActResult:
        result = self._agent.act(obs, **kwargs)
        if self._armed:
            self.first, self._armed = np.array(result.chunks, np.float32), False
        return result

    def __getattr__(self, name: str) -> Any:
        return getattr(self._agent, name)


def _rollouts(
    agent: Agent, envs: Any, reset_seeds: Sequence[int], rollouts: int, seed: int, bar: tqdm
) -> tuple[Array, Array]:
    """`rollouts` prior-only episodes from each reset seed.

    Returns success [R, N] and first chunks [R, N, h, A]; act call j of the runner uses
    seed `seed + j`.
    """
    from dice_rl.gym import VectorRunner

    proxy = _FirstChunks(agent)
    runner = VectorRunner(envs, proxy, mode="prior_only", push=False, act_seed=seed)  # type: ignore[arg-type]
    pairs = [(r, j) for r in range(len(reset_seeds)) for j in range(rollouts)]
    n = envs.num_envs
    success = np.zeros((len(reset_seeds), rollouts), dtype=bool)
    first = np.zeros((len(reset_seeds), rollouts, agent.horizon, agent.act_dim), np.float32)
    for start in range(0, len(pairs), n):
        group = pairs[start : start + n]
        want = len(group)
        seeds = [int(reset_seeds[group[min(i, want - 1)][0]]) for i in range(n)]
        proxy.arm()
        runner.reset(seed=seeds)  # type: ignore[arg-type]
        result = np.full(want, -1)
        while (result < 0).any():
            _, _, _, _, infos = runner.step()
            for i in np.flatnonzero(infos["_episode"][:want] & (result < 0)):
                result[i] = int(infos["episode"]["success"][i])
        assert proxy.first is not None
        for i, (r, j) in enumerate(group):
            success[r, j] = bool(result[i])
            first[r, j] = proxy.first[i]
        bar.update(want)
    return success, first


def _prior_fingerprint(agent: Agent, obs: Array, z: Array) -> Array:
    return np.array(agent.act(obs, mode="prior_only", noise=z).chunks)


def _refused(agent: Agent, err: FailedPreconditionError) -> ValueError:
    return ValueError(
        f"checkpoints: agent {agent.agent_id!r} cannot change its prior (server: "
        f"{err.message}); the sweep needs a freshly pretrained agent, before any env or "
        "gradient step, in the server process that pretrained it"
    )


def kept_steps(agent: Agent) -> list[int]:
    """The pretraining checkpoint steps `select_prior` accepts (`AgentInfo.prior_checkpoints`).

    Raises:
        ValueError: The agent cannot select a prior (trained, or not pretrained in this
            server process: nothing kept).
    """
    kept = [int(s) for s in agent.describe().prior_checkpoints]
    if not kept:
        raise ValueError(
            f"checkpoints: agent {agent.agent_id!r} has no pretraining checkpoints to select "
            "(the sweep needs an agent pretrained by this server process, before any env or "
            "gradient step)"
        )
    return kept


def _select(agent: Agent, step: int) -> None:
    try:
        agent.select_prior(int(step))
    except NotFoundError as err:
        raise ValueError(
            f"checkpoints: step {step} is not a kept pretraining checkpoint of agent "
            f"{agent.agent_id!r} (server: {err.message})"
        ) from None
    except FailedPreconditionError as err:
        raise _refused(agent, err) from None


def sweep_checkpoints(
    agent: Agent,
    envs: Any,
    steps: Sequence[int] | None = None,
    *,
    reset_seeds: int | Sequence[int] = 10,
    rollouts: int = 8,
    seed: int = 0,
    bins: int = BINS,
    progress: bool = True,
) -> dict[str, Any]:
    """Rollout-based GoodCov / BadCov / BadEnt of each pretraining checkpoint (module doc).

    Every checkpoint in `steps` becomes the prior in turn (`select_prior`), and from each
    reset seed `rollouts` prior-only episodes run on `envs` (a SAME_STEP autoreset vector
    env; no push). Every step is checked against the kept ones before any rollout. The
    prior the agent had is restored afterwards: the kept checkpoint whose prior chunks on
    fixed latents equal the ones before the sweep (`restored_step`).

    Args:
        agent: A freshly pretrained agent (no env or gradient step yet).
        envs: A Gymnasium vector env of the agent's task.
        steps: Pretraining checkpoint steps (`PretrainProgress.checkpoint_steps`); None:
            every kept one.
        reset_seeds: The reset seeds, or how many (`RESET_SEED + i`).
        rollouts: Prior-only episodes per reset seed.
        seed: Act seed of the first act call of each checkpoint's rollouts.
        bins: Histogram bins of BadEnt.
        progress: Show tqdm bars.

    Raises:
        ValueError: Bad arguments, an unknown step, or an agent that cannot select priors;
            the message names the argument.
    """
    rollouts = _check_int(rollouts, "rollouts")
    if isinstance(reset_seeds, (int, np.integer)) and not isinstance(reset_seeds, bool):
        seeds = [RESET_SEED + i for i in range(_check_int(reset_seeds, "reset_seeds"))]
    else:
        seeds = [int(s) for s in reset_seeds]  # type: ignore[union-attr]
        if not seeds:
            raise ValueError("reset_seeds: expected at least one seed, got none")
    if steps is not None:
        steps = [_check_int(s, "checkpoints", 0) for s in steps]
        if not steps:
            raise ValueError("checkpoints: expected at least one pretraining checkpoint step")
    counters = agent.describe().counters
    if counters.env_steps or counters.grad_steps:
        raise ValueError(
            f"checkpoints: agent {agent.agent_id!r} has {counters.env_steps} env steps and "
            f"{counters.grad_steps} gradient steps; select_prior is refused after training, "
            "so a sweep needs a freshly pretrained agent (score a trained agent with the "
            "critic metrics instead)"
        )
    kept = kept_steps(agent)
    if steps is None:
        steps = kept
    elif unknown := [s for s in steps if s not in kept]:
        raise ValueError(
            f"checkpoints: step {unknown[0]} is not a kept pretraining checkpoint of agent "
            f"{agent.agent_id!r} (kept: {kept})"
        )
    low, high, source = action_bounds(agent.describe())
    obs0 = np.asarray(envs.reset(seed=seeds[0])[0], np.float32)[:1]
    z0 = np.random.default_rng([seed, 2]).standard_normal((1, 1, agent.horizon, agent.act_dim))
    z0 = z0.astype(np.float32)
    before = _prior_fingerprint(agent, obs0, z0)
    original: int | None = None
    if kept is None:  # no list to check against: select each step once first
        for step in steps:
            _select(agent, step)
            if original is None and np.array_equal(_prior_fingerprint(agent, obs0, z0), before):
                original = step
    records = []
    total = len(steps) * len(seeds) * rollouts
    bar = tqdm(total=total, desc="sweep rollouts", unit="ep", disable=not progress)
    with bar:
        for step in steps:
            _select(agent, step)
            if original is None and np.array_equal(_prior_fingerprint(agent, obs0, z0), before):
                original = step
            bar.set_postfix(step=step)
            success, first = _rollouts(agent, envs, seeds, rollouts, seed, bar)
            good_seed = success.any(axis=1)
            norm = normalize_chunks(first, low, high)
            ent, per = bad_entropy(norm, ~success, bins)
            records.append({
                "step": step, "good_cov": float(good_seed.mean()),
                "bad_cov": 1.0 - float(good_seed.mean()), "bad_ent": ent,
                "bad_ent_seeds": sum(v is not None for v in per),
                "success_rate": float(success.mean()),
                "per_seed_successes": success.sum(axis=1).tolist(),
            })  # fmt: skip
    for step in [] if original is not None else [s for s in kept or [] if s not in steps]:
        _select(agent, step)
        if np.array_equal(_prior_fingerprint(agent, obs0, z0), before):
            original = step
            break
    if original is not None:
        _select(agent, original)
    return {
        "estimator": "rollouts",
        "good_cov_definition": "fraction of reset seeds where at least one of `rollouts` "
        "prior-only episodes succeeds",
        "bad_ent_definition": "entropy of the first chunks of the failed rollouts per reset "
        "seed (seeds with >= 2 failures)",
        "reset_seeds": seeds,
        "rollouts": rollouts,
        "act_seed": seed,
        "action_bounds": source,
        "kept_steps": kept,
        "checkpoints": records,
        "restored_step": original,
        "note": None
        if original is not None
        else "the prior before the sweep matched no kept checkpoint (an imported prior?); "
        "the agent keeps the last one selected",
    }


# -- contraction --------------------------------------------------------------------

CONTRACTION_DELTA = 0.01
"""Default std of the start perturbation: rad on the arm joints and the object yaws, m on the
object x / y positions."""
CONTRACTION_POLICIES = ("prior", "finetuned", "residual", "expert")
"""The policies `contraction` rolls out by default (`POLICY_MODES` for the agent's)."""
POLICY_MODES: dict[str, ActMode] = {
    "prior": "prior_only", "finetuned": "best_of_n", "residual": "residual",
}  # fmt: skip
"""The act mode of each agent policy; `expert` is the task's scripted expert."""


BOUNDS = ("agent", "demos", "raw")
"""Which bounds normalise the contraction distance (`observation_bounds`)."""


def observation_bounds(
    info: agent_pb2.AgentInfo | None,
    demos: Sequence[Episode] | None = None,
    which: str = "agent",
) -> tuple[Array | None, Array | None, str]:
    """Per-coordinate bounds [obs_dim] of the contraction distance, and their source.

    `which="agent"`: `info.obs_spec.low/high` when the server reports them (source
    `"obs_spec"`; it does not at present, and its policies see raw observations), else none
    (`"raw"`); `"demos"`: the min / max over every observation of `demos` (`"demos"`);
    `"raw"`: none.

    Raises:
        ValueError: `which` is unknown, or `"demos"` without demos.
    """
    if which not in BOUNDS:
        raise ValueError(f"bounds: expected one of {list(BOUNDS)}, got {which!r}")
    if which == "demos":
        if not demos:
            raise ValueError("bounds: 'demos' needs demonstrations, got none")
        obs = np.concatenate([np.asarray(ep.obs, np.float64) for ep in demos])
        return obs.min(0), obs.max(0), "demos"
    if which == "agent" and info is not None:
        spec = info.obs_spec
        o = int(spec.shape[-1])
        if len(spec.low) == o and len(spec.high) == o:
            return np.asarray(spec.low, np.float64), np.asarray(spec.high, np.float64), "obs_spec"
    return None, None, "raw"


def normalize_obs(obs: npt.ArrayLike, low: Array | None, high: Array | None) -> Array:
    """Observations [..., obs_dim] min-max mapped to [-1, 1]: `2 (x - lo) / (hi - lo) - 1`.

    A coordinate whose range is below 1e-6 maps to 0; without bounds (`low` None) the
    observations are returned as float64.
    """
    x = np.asarray(obs, dtype=np.float64)
    return x if low is None or high is None else normalize_chunks(x, low, high)


def squared_distances(
    a: npt.ArrayLike, b: npt.ArrayLike, low: Array | None = None, high: Array | None = None
) -> npt.NDArray[np.float64]:
    """`|n(a_t) - n(b_t)|^2` for t < min(len(a), len(b)); n is `normalize_obs`.

    Example:
        >>> squared_distances([[0, 0], [1, 0]], [[1, 0], [1, 2], [5, 5]]).tolist()
        [1.0, 4.0]
    """
    xa, xb = np.asarray(a, np.float64), np.asarray(b, np.float64)
    n = min(len(xa), len(xb))
    diff = normalize_obs(xa[:n], low, high) - normalize_obs(xb[:n], low, high)
    return np.square(diff).sum(axis=-1)


def contraction_curve(
    a: npt.ArrayLike, b: npt.ArrayLike, low: Array | None = None, high: Array | None = None
) -> npt.NDArray[np.float64]:
    """`c(t) = |n(a_t) - n(b_t)|^2 / |n(a_0) - n(b_0)|^2` for t < min(len(a), len(b)).

    c(0) is 1 exactly (a finite non-zero number over itself).

    Raises:
        ValueError: The starts are identical (after normalisation): c is undefined.

    Example:
        >>> contraction_curve([[0, 0], [1, 0], [0, 0]], [[1, 0], [1, 2], [0, 0]]).tolist()
        [1.0, 4.0, 0.0]
    """
    d = squared_distances(a, b, low, high)
    if len(d) == 0 or not d[0] > 0:
        got = "no rows" if len(d) == 0 else f"{d[0]!r}"
        raise ValueError(
            f"starts: expected |s_0 - s'_0|^2 > 0 (distinct starts), got {got}: c(t) is "
            "undefined for identical starts"
        )
    return d / d[0]


def summarize_curves(curves: Sequence[npt.ArrayLike], steps: int) -> dict[str, list[Any]]:
    """Per t = 0 .. steps, the statistics of c(t) over the curves that reach t.

    `count`, `mean`, `median`, `q25` and `q75` (numpy's linear-interpolation percentiles);
    NaN where no curve reaches t.

    Example:
        >>> summarize_curves([[1.0, 0.5], [1.0]], 2)["count"]
        [2, 1, 0]
    """
    out: dict[str, list[Any]] = {k: [] for k in ("count", "mean", "median", "q25", "q75")}
    arrays = [np.asarray(c, np.float64) for c in curves]
    for t in range(steps + 1):
        col = np.array([c[t] for c in arrays if len(c) > t])
        out["count"].append(len(col))
        if len(col) == 0:
            for key in ("mean", "median", "q25", "q75"):
                out[key].append(math.nan)
            continue
        q25, q50, q75 = np.percentile(col, [25, 50, 75])
        out["mean"].append(float(col.mean()))
        out["median"].append(float(q50))
        out["q25"].append(float(q25))
        out["q75"].append(float(q75))
    return out


def _perturbable(env: Any, task: str) -> Any:
    """The robosuite adapter under `env`, or a ValueError naming the task."""
    from dice_rl.envs.robosuite import RobosuiteEnv

    adapter = getattr(env, "unwrapped", env)
    if not isinstance(adapter, RobosuiteEnv):
        raise ValueError(
            f"task: {task!r} cannot be perturbed: the contraction sets the simulator state "
            "of dice_rl.envs.robosuite envs (robosuite/lift, robosuite/can, "
            f"robosuite/square), got a {type(adapter).__name__}"
        )
    if adapter.obs_mode != "state":
        raise ValueError(
            f"task: {task!r}: expected a robosuite env with obs='state' (the distance is on "
            f"the state vector), got obs={adapter.obs_mode!r}"
        )
    return adapter


def _yaw_wxyz(q: Array, yaw: float) -> Array:
    """The wxyz quaternion `q` turned by `yaw` about world z (`q_z(yaw) * q`)."""
    c, s = math.cos(yaw / 2), math.sin(yaw / 2)
    w, x, y, z = q
    return np.array([c * w - s * z, c * x - s * y, c * y + s * x, c * z + s * w])


def reset_perturbed(
    env: Any, *, seed: int, delta: float, rng: np.random.Generator, task: str = ""
) -> npt.NDArray[np.float32]:
    """`env.reset(seed=seed)` at a nearby start: N(0, delta^2) on the robot and the objects.

    Draws from `rng`, in this order: for every robot, one value per arm joint of its
    `init_qpos` (rad), added to `init_qpos` for this reset only, so that robosuite's own
    reset puts the arm there (its joint noise from the same seed on top, its controllers
    initialised at that pose); then for every free joint of the model, in joint order (the
    objects), x, y (m) and a yaw (rad) about world z, added to the placement robosuite just
    drew, inside its reset (`_reset_internal`, before it forwards the simulator and reads
    the observations: the observables' sampling clock is the plain reset's). The objects'
    z, their other rotations, the gripper fingers and every velocity are kept, so the
    objects still rest on their supports. With `delta = 0` the start is exactly
    `reset(seed=seed)`'s, and so is the episode.

    Args:
        env: A `dice_rl.envs.robosuite` env with `obs="state"` (or a wrapper of one).
        seed: The reset seed.
        delta: Noise std (>= 0).
        rng: The generator of the noise.
        task: Named in the error for an env that cannot be perturbed.

    Returns:
        The perturbed start's observation (`env.reset`'s).

    Raises:
        ValueError: `env` is not a robosuite state env (the message names `task`), or
            `delta` is negative.
    """
    adapter = _perturbable(env, task or repr(env))
    if not math.isfinite(float(delta)) or delta < 0:
        raise ValueError(f"delta: expected a finite number >= 0, got {delta!r}")
    import mujoco

    sim_env = adapter._sim
    robots = list(sim_env.robots)
    saved = [r.init_qpos for r in robots]
    shifted = [np.asarray(q, np.float64) + rng.normal(0.0, delta, len(q)) for q in saved]
    model = sim_env.sim.model._model
    free = [
        int(model.jnt_qposadr[j])
        for j in range(model.njnt)
        if int(model.jnt_type[j]) == int(mujoco.mjtJoint.mjJNT_FREE)
    ]
    moves = rng.normal(0.0, delta, (len(free), 3))
    placed = sim_env._reset_internal  # the env's own (bound) method

    def reset_internal() -> None:
        placed()
        qpos = sim_env.sim.data._data.qpos
        for adr, (dx, dy, yaw) in zip(free, moves, strict=True):
            qpos[adr] += dx
            qpos[adr + 1] += dy
            qpos[adr + 3 : adr + 7] = _yaw_wxyz(qpos[adr + 3 : adr + 7], yaw)

    sim_env._reset_internal = reset_internal
    try:
        for robot, q in zip(robots, shifted, strict=True):
            robot.init_qpos = q
        obs, _ = env.reset(seed=seed)
    finally:
        del sim_env._reset_internal  # the class's method again
        for robot, q in zip(robots, saved, strict=True):
            robot.init_qpos = q
    return np.asarray(obs, np.float32)


class _ChunkPolicy:
    """An agent's act mode with given latents: act call j (at step j*h) uses `z[j]`."""

    def __init__(self, agent: Agent, mode: ActMode, z: Array, low: Array, high: Array) -> None:
        self.agent, self.mode, self.h = agent, mode, agent.horizon
        self.z = z if mode == "best_of_n" else z[:, :1]
        self.low, self.high = low, high
        self.t, self.chunk = 0, np.zeros((self.h, agent.act_dim), np.float32)

    def start(self, obs: Array) -> None:
        self.t = 0

    def act(self, obs: Array) -> Array:
        if self.t % self.h == 0:
            j = self.t // self.h
            k = self.z.shape[1] if self.mode == "best_of_n" else None
            row = np.asarray(obs, np.float32)[None]
            r = self.agent.act(row, mode=self.mode, k=k, noise=self.z[j][None])
            self.chunk = np.asarray(r.chunks, np.float32)[0]
        action = self.chunk[self.t % self.h]
        self.t += 1
        return np.clip(action, self.low, self.high).astype(np.float32)


class _ExpertPolicy:
    """The task's scripted expert, its noise seeded with `seed` at every start."""

    def __init__(self, expert: Any, seed: int) -> None:
        self.expert, self.seed = expert, seed

    def start(self, obs: Array) -> None:
        self.expert.reset(obs, seed=self.seed)

    def act(self, obs: Array) -> Array:
        return np.asarray(self.expert.act(obs), np.float32)


def _roll(env: Any, obs0: Array, policy: Any, steps: int) -> tuple[Array, bool]:
    """Observations s_0 .. s_T (T <= steps: the episode may end first) and success."""
    rows, obs, success = [np.asarray(obs0, np.float64)], obs0, False
    policy.start(obs0)
    for _ in range(steps):
        obs, _, terminated, truncated, _ = env.step(policy.act(obs))
        rows.append(np.asarray(obs, np.float64))
        if terminated or truncated:
            success = bool(terminated)
            break
    return np.stack(rows), success


def _start_b(env: Any, seed: int, delta: float, rng_seed: list[int], task: str) -> Array:
    """Start B of a pair: `reset_perturbed` with a fresh `default_rng(rng_seed)`."""
    rng = np.random.default_rng(rng_seed)
    return reset_perturbed(env, seed=seed, delta=delta, rng=rng, task=task)


def _check_policies(policies: Sequence[str], name: str = "policies") -> list[str]:
    names = [policies] if isinstance(policies, str) else list(policies)
    unknown = [p for p in names if p not in CONTRACTION_POLICIES]
    if not names or unknown or len(set(names)) != len(names):
        raise ValueError(
            f"{name}: expected distinct names of {list(CONTRACTION_POLICIES)}, got {names!r}"
        )
    return names


def contraction(
    agent: Agent | None,
    task: str,
    *,
    pairs: int,
    delta: float = CONTRACTION_DELTA,
    steps: int | None = None,
    policies: Sequence[str] = CONTRACTION_POLICIES,
    expert_noise: float = 0.0,
    bounds: str = "agent",
    demos: Sequence[Episode] | None = None,
    env: Any = None,
    reset_seed: int = RESET_SEED,
    seed: int = 0,
    progress: bool = False,
) -> dict[str, Any]:
    """The contraction of nearby starts under each policy (module docstring), per step.

    For pair i: start A is `reset(seed=reset_seed + i)`, start B `reset_perturbed` from the
    same seed with noise from `default_rng([seed, 4, i])`. Each policy runs from A and from
    B for up to `steps` env steps with the same randomness: agent policies with the latents
    `z_i ~ N(0, I)` [ceil(steps / h), K, h, A] from `default_rng([seed, 3, i])` (act call j
    of both rollouts uses `z_i[j]`, all K candidates for best-of-N, the first for
    prior-only and residual; K = the agent's `act.k`), the expert with noise seed
    `reset_seed + i`. The pair's curve `c(t) = |n(s_t) - n(s'_t)|^2 / |n(s_0) - n(s'_0)|^2`
    (`contraction_curve`) stops where either episode ends; per t the pairs that reach it
    are summarised (`summarize_curves`).

    Args:
        agent: The agent (None when `policies` is only `expert`).
        task: The task id; a robosuite task (its simulator state is perturbed).
        pairs: Start pairs (>= 1).
        delta: Perturbation std (> 0; see `reset_perturbed`).
        steps: Env steps per rollout (None: the env's horizon).
        policies: Among `CONTRACTION_POLICIES`.
        expert_noise: The scripted expert's action noise std (0: the clean expert).
        bounds: What normalises the distance (`observation_bounds`): `"agent"` (the
            agent's observation bounds if it reports them, else raw observations),
            `"demos"` (the demos' min / max) or `"raw"`.
        demos: The demonstrations, for `bounds="demos"`.
        env: An env of `task` to use (None: one is made and closed).
        reset_seed: Pair i starts from reset seed `reset_seed + i`.
        seed: Seeds the perturbations and the latents.
        progress: A tqdm bar.

    Returns:
        The `contraction` part of `analysis.json`.

    Raises:
        ValueError: A bad argument, or a task that cannot be perturbed (named in the message).
    """
    pairs = _check_int(pairs, "pairs")
    delta = _check_number(delta, "delta", positive=True)
    names = _check_policies(policies)
    _check_number(expert_noise, "expert_noise")
    if bounds not in BOUNDS:
        raise ValueError(f"bounds: expected one of {list(BOUNDS)}, got {bounds!r}")
    _check_int(seed, "seed", 0)
    _check_int(reset_seed, "reset_seed", 0)
    if steps is not None:
        steps = _check_int(steps, "steps")
    if agent is None and any(p != "expert" for p in names):
        raise ValueError(f"agent: required for the policies {[p for p in names if p != 'expert']}")
    info = agent.describe() if agent is not None else None
    if info is not None and info.prior_kind == "external" and any(p != "expert" for p in names):
        raise ValueError(
            "agent: its prior is external (the client makes the base chunks); the contraction "
            "samples a server-side prior from given latents"
        )
    from dice_rl import tasks

    own = env is None
    if own:
        tasks.check_task(task, "task")
        from dice_rl.finetune import _quiet_env

        env = _quiet_env(task)
    try:
        adapter = _perturbable(env, task)
        steps = adapter.horizon if steps is None else steps
        obs_dim = int(adapter.state_space.shape[0])
        act_dim = int(env.action_space.shape[0])
        if agent is not None and (agent.obs_dim, agent.act_dim) != (obs_dim, act_dim):
            raise ValueError(
                f"task: {task!r} has obs_dim {obs_dim} and act_dim {act_dim}, expected the "
                f"agent's {agent.obs_dim} and {agent.act_dim}"
            )
        low, high, source = observation_bounds(info, demos, bounds)
        expert = tasks.make_expert(task, expert_noise) if "expert" in names else None
        a_low = np.asarray(env.action_space.low, np.float32)
        a_high = np.asarray(env.action_space.high, np.float32)
        k = max(int(info.default_k), 1) if info is not None else 1
        seeds = [reset_seed + i for i in range(pairs)]
        curves: dict[str, list[Array]] = {p: [] for p in names}
        episodes: dict[str, list[dict[str, Any]]] = {p: [] for p in names}
        d0: list[float] = []
        skipped: list[dict[str, Any]] = []
        bar = tqdm(total=pairs * len(names), desc="contraction", unit="pair", disable=not progress)
        with bar:
            for i, s in enumerate(seeds):
                obs_a = np.asarray(env.reset(seed=s)[0], np.float32)
                obs_b = _start_b(env, s, delta, [seed, 4, i], task)
                start_sq = float(squared_distances([obs_a], [obs_b], low, high)[0])
                d0.append(start_sq)
                if not start_sq > 0:  # the perturbation does not show in the distance
                    skipped.append({"reset_seed": s, "reason": "identical starts"})
                    bar.update(len(names))
                    continue
                z = None
                if agent is not None:
                    calls = -(-steps // agent.horizon)
                    z = np.random.default_rng([seed, 3, i]).standard_normal(
                        (calls, k, agent.horizon, agent.act_dim)
                    )
                    z = z.astype(np.float32)
                for name in names:
                    policy: Any
                    if name == "expert":
                        policy = _ExpertPolicy(expert, s)
                    else:
                        assert agent is not None and z is not None
                        policy = _ChunkPolicy(agent, POLICY_MODES[name], z, a_low, a_high)
                    obs_a = np.asarray(env.reset(seed=s)[0], np.float32)
                    traj_a, ok_a = _roll(env, obs_a, policy, steps)
                    obs_b = _start_b(env, s, delta, [seed, 4, i], task)
                    traj_b, ok_b = _roll(env, obs_b, policy, steps)
                    curves[name].append(contraction_curve(traj_a, traj_b, low, high))
                    episodes[name].append({
                        "reset_seed": s, "steps": [len(traj_a) - 1, len(traj_b) - 1],
                        "success": [ok_a, ok_b],
                    })  # fmt: skip
                    bar.update(1)
    finally:
        if own:
            env.close()
    return {
        "definition": "c(t) = |n(s_t) - n(s'_t)|^2 / |n(s_0) - n(s'_0)|^2 per pair (s: from "
        "reset(seed), s': from the perturbed start, same latents / act seeds), summarised "
        "over the pairs whose episodes both last t steps",
        "task": task,
        "pairs": pairs,
        "delta": delta,
        "steps": steps,
        "reset_seeds": seeds,
        "seed": seed,
        "perturbation": "N(0, delta^2) on every robot arm joint of init_qpos (rad, through "
        "robosuite's reset) and on every free joint's x, y (m) and yaw about world z (rad); "
        "z, other rotations, gripper and velocities unchanged",
        "bounds": bounds,
        "normalisation": source,
        "normalisation_definition": {
            "obs_spec": "2 (x - lo) / (hi - lo) - 1 with the agent's obs_spec bounds",
            "demos": "2 (x - lo) / (hi - lo) - 1 with the demos' per-coordinate min / max "
            "(range < 1e-6: 0)",
            "raw": "raw observations (the agent reports no observation bounds; its "
            "policies see raw observations)"
            if bounds == "agent"
            else "raw observations",
        }[source],
        "expert_noise": float(expert_noise),
        "latents": f"default_rng([seed, 3, i]) N(0, I) [ceil(steps / h), K = {k}, h, A]; act "
        "call j of both rollouts uses z[j] (best_of_n all K, prior_only / residual the first)",
        "start_sq_distance": d0,
        "skipped_pairs": skipped,
        "t": list(range(steps + 1)),
        "policies": {
            name: {
                "mode": POLICY_MODES.get(name, "scripted expert"),
                **summarize_curves(curves[name], steps),
                "episodes": episodes[name],
            }
            for name in names
        },
    }


# -- plots --------------------------------------------------------------------------


def _save(fig: Any, path: Path) -> None:
    import matplotlib.pyplot as plt

    tmp = path.with_name(f".{path.name}.tmp")
    fig.tight_layout()
    fig.savefig(tmp, format="png")
    plt.close(fig)
    os.replace(tmp, path)


def plot_sharpening(path: Path, sharp: Mapping[str, Any], title: str = "") -> None:
    """DeltaV vs DeltaH per anchor as a scatter PNG, the correlation in the title."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    dv = [r["delta_v"] for r in sharp["anchors"]]
    dh = [r["delta_h"] for r in sharp["anchors"]]
    corr = sharp["correlation"]
    fig, ax = plt.subplots(figsize=(5, 4), dpi=100)
    ax.scatter(dh, dv, s=14, alpha=0.7)
    ax.axhline(0, color="gray", lw=0.8)
    ax.axvline(0, color="gray", lw=0.8)
    c = "n/a" if corr is None else f"{corr:+.2f}"
    head = f"{title}\n" if title else ""
    ax.set_xlabel("ΔH (entropy, finetuned - prior, nats)")
    ax.set_ylabel("ΔV (mean Q, finetuned - prior)")
    ax.set_title(f"{head}sharpening: corr {c} over {len(dv)} anchors", fontsize=10)
    ax.grid(alpha=0.3)
    _save(fig, path)


def plot_sweep(path: Path, sweep: Mapping[str, Any], title: str = "") -> None:
    """GoodCov / BadCov bars and BadEnt (right axis) per pretraining checkpoint."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    recs = sweep["checkpoints"]
    x = np.arange(len(recs))
    fig, ax = plt.subplots(figsize=(max(5, 1.2 * len(recs) + 2), 4), dpi=100)
    ax.bar(x - 0.2, [r["good_cov"] for r in recs], 0.4, label="GoodCov")
    ax.bar(x + 0.2, [r["bad_cov"] for r in recs], 0.4, label="BadCov")
    ax.set(xticks=x, xticklabels=[str(r["step"]) for r in recs], ylim=(0, 1.05))
    ax.set(xlabel="pretraining step", ylabel="coverage (rollouts)")
    ent = [np.nan if r["bad_ent"] is None else r["bad_ent"] for r in recs]
    ax2 = ax.twinx()
    ax2.plot(x, ent, "o-", color="black", label="BadEnt")
    ax2.set(ylabel="BadEnt (nats)", ylim=(0, math.log(BINS) * 1.05))
    lines = ax.get_legend_handles_labels()
    lines2 = ax2.get_legend_handles_labels()
    ax.legend(lines[0] + lines2[0], lines[1] + lines2[1], loc="upper right", fontsize=8)
    head = f"{title}\n" if title else ""
    ax.set_title(f"{head}pretraining checkpoints (rollout estimates)", fontsize=10)
    _save(fig, path)


def _floats(values: Sequence[float | None]) -> Array:
    return np.array([math.nan if v is None else v for v in values], np.float64)


def plot_contraction(path: Path, part: Mapping[str, Any], title: str = "") -> None:
    """Median c(t) per policy on a log y axis, the interquartile range shaded."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    t = np.asarray(part["t"])
    fig, ax = plt.subplots(figsize=(6, 4), dpi=100)
    for name, rec in part["policies"].items():
        (line,) = ax.plot(t, _floats(rec["median"]), label=f"{name} ({rec['mode']})")
        ax.fill_between(
            t, _floats(rec["q25"]), _floats(rec["q75"]), color=line.get_color(), alpha=0.2, lw=0
        )
    ax.axhline(1.0, color="gray", lw=0.8, ls="--")
    ax.set_yscale("log", nonpositive="mask")
    ax.set(xlabel="env step t", ylabel="c(t) = |s_t - s'_t|² / |s_0 - s'_0|²")
    head = f"{title}\n" if title else ""
    ax.set_title(
        f"{head}contraction: median and IQR over {part['pairs']} pairs, delta "
        f"{part['delta']:g}, {part['normalisation']} obs",
        fontsize=10,
    )
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3, which="both")
    _save(fig, path)


# -- everything ---------------------------------------------------------------------


def analyze(
    agent: Agent,
    demos: Sequence[Episode] | None = None,
    *,
    out: str | os.PathLike[str] | None = None,
    alpha: float = ALPHA,
    k: int = 16,
    max_anchors: int = 128,
    anchor_every: int = 5,
    seed: int = 0,
    critic: bool = True,
    checkpoints: Sequence[int] | str | None = None,
    envs: Any = None,
    reset_seeds: int | Sequence[int] = 10,
    rollouts: int = 8,
    batch_rows: int = 1024,
    progress: bool = True,
    title: str = "",
    contraction_options: Mapping[str, Any] | None = None,
) -> dict[str, Any]:
    """The critic metrics and sharpening of `agent` on `demos`, a sweep, the contraction.

    Args:
        agent: The agent (its critic scores the samples).
        demos: Demonstrations (the anchors); required with `critic`.
        out: Folder for `analysis.json` and the PNGs (None: nothing written).
        alpha: The good indicator's `Q >= alpha * G_hat` factor (>= 0).
        k: Latents per anchor (>= 1).
        max_anchors: At most this many anchors.
        anchor_every: Every this-many-th demo state is an anchor candidate.
        seed: Seeds the anchor subset (`[seed, 0]`), the latents (`[seed, 1]`), the
            sweep's act calls and the contraction's perturbations and latents.
        critic: Compute the critic metrics and sharpening.
        checkpoints: Pretraining checkpoint steps to sweep with rollouts, or "all" (every
            kept one); None: no sweep.
        envs: The sweep's vector env.
        reset_seeds: The sweep's reset seeds, or how many.
        rollouts: The sweep's episodes per reset seed.
        batch_rows: Rows per act request.
        progress: tqdm bars.
        title: Plot title prefix.
        contraction_options: Keyword arguments of `contraction` (at least `task` and
            `pairs`; the agent, `demos`, `seed` and `progress` are this call's); None: no
            contraction analysis.

    Returns:
        The content of `analysis.json`.

    Raises:
        ValueError: A bad argument (named in the message).
    """
    alpha = _check_number(alpha, "alpha")
    k = _check_int(k, "k")
    max_anchors = _check_int(max_anchors, "anchors")
    anchor_every = _check_int(anchor_every, "anchor_every")
    _check_int(seed, "seed", 0)
    if isinstance(checkpoints, str) and checkpoints != "all":
        raise ValueError(f"checkpoints: expected steps or 'all', got {checkpoints!r}")
    if not critic and checkpoints is None and contraction_options is None:
        raise ValueError(
            "critic / checkpoints: nothing to do (no critic metrics, no sweep, no contraction)"
        )
    if critic and not demos:
        raise ValueError("demos: the critic metrics need the demonstrations (anchors)")
    if checkpoints is not None and envs is None:
        raise ValueError("envs: a checkpoint sweep needs an env to roll out in")
    info = agent.describe()
    if info.prior_kind == "external":
        raise ValueError(
            "agent: its prior is external (the client makes the base chunks, dice_rl.vla); "
            "analyze samples a server-side prior from given latents"
        )
    if not info.ready:
        raise ValueError(f"agent: {info.agent_id!r} is not pretrained yet")
    cfg = tomllib.loads(info.config_toml)
    h, gamma = int(cfg["task"]["horizon"]), float(cfg["learner"]["gamma"])
    result: dict[str, Any] = {
        "agent": {
            "agent_id": info.agent_id, "grad_steps": int(info.counters.grad_steps),
            "env_steps": int(info.counters.env_steps),
            "policy_version": int(info.policy_version), "prior_kind": info.prior_kind,
            "critic_heads": int(info.critic_heads),
        },
        "settings": {
            "alpha": alpha, "k": k, "max_anchors": max_anchors, "anchor_every": anchor_every,
            "seed": seed, "bins": BINS, "range": [-1.0, 1.0], "gamma": gamma, "horizon": h,
            "reduction": cfg["learner"].get("reduction", "min"),
            "demos_end_at_success": bool(cfg["replay"].get("demos_end_at_success", True)),
        },
    }  # fmt: skip
    if critic:
        assert demos is not None
        result["critic"] = _critic_part(
            agent, info, cfg, demos, result["settings"], batch_rows, progress
        )
    if contraction_options is not None:
        options = dict(contraction_options)
        if "task" not in options or "pairs" not in options:
            raise ValueError(
                f"contraction_options: expected at least 'task' and 'pairs', got {sorted(options)}"
            )
        result["contraction"] = contraction(
            agent, demos=demos, seed=seed, progress=progress, **options
        )
    if checkpoints is not None:
        steps = None if isinstance(checkpoints, str) else checkpoints
        result["sweep"] = sweep_checkpoints(
            agent, envs, steps, reset_seeds=reset_seeds, rollouts=rollouts, seed=seed,
            progress=progress,
        )  # fmt: skip
    result = _clean(result)
    if out is not None:
        folder = Path(out)
        folder.mkdir(parents=True, exist_ok=True)
        import json

        tmp = folder / ".analysis.json.tmp"
        tmp.write_text(json.dumps(result, indent=2) + "\n")
        os.replace(tmp, folder / "analysis.json")
        if "critic" in result:
            plot_sharpening(folder / "sharpening.png", result["critic"]["sharpening"], title)
        if "sweep" in result:
            plot_sweep(folder / "sweep.png", result["sweep"], title)
        if "contraction" in result:
            plot_contraction(folder / "contraction.png", result["contraction"], title)
    return result


def _critic_part(
    agent: Agent,
    info: agent_pb2.AgentInfo,
    cfg: Mapping[str, Any],
    demos: Sequence[Episode],
    settings: Mapping[str, Any],
    batch_rows: int,
    progress: bool,
) -> dict[str, Any]:
    anchors = select_anchors(
        demos, h=settings["horizon"], gamma=settings["gamma"], every=settings["anchor_every"],
        max_anchors=settings["max_anchors"], seed=settings["seed"],
        end_at_success=settings["demos_end_at_success"],
    )  # fmt: skip
    low, high, source = action_bounds(info, demos)
    h, a = agent.horizon, agent.act_dim
    z = np.random.default_rng([settings["seed"], 1]).standard_normal(
        (len(anchors), settings["k"], h, a)
    )
    z = z.astype(np.float32)
    bar = tqdm(total=2, desc="critic metrics", unit="mode", disable=not progress)
    with bar:
        prior = policy_samples(agent, anchors.obs, z, "prior_only", batch_rows=batch_rows)
        bar.update(1)
        fine = policy_samples(agent, anchors.obs, z, "residual", batch_rows=batch_rows)
        bar.update(1)
    metrics = critic_metrics(prior, anchors.g_hat, low, high, settings["alpha"])
    sharp = sharpening(prior, fine, low, high)
    per_good = metrics.pop("per_anchor_good_frac")
    per_ent = metrics.pop("per_anchor_bad_ent")
    for i, rec in enumerate(sharp["anchors"]):
        sharp["anchors"][i] = {
            "episode": int(anchors.episode[i]), "t": int(anchors.t[i]), **rec
        }  # fmt: skip
    grad_steps = int(info.counters.grad_steps)
    return {
        "estimator": "critic",
        "warning": None
        if grad_steps
        else "the critic has had no gradient step: its Q values (and every number here but "
        "the entropies) say nothing yet",
        "q": f"the act response's reduced Q ({settings['reduction']} over "
        f"{info.critic_heads} heads) of each prior chunk",
        "action_bounds": source,
        "anchor_candidates": anchors.candidates,
        **metrics,
        "mean_q_prior": float(prior.q.mean()),
        "mean_g_hat": float(anchors.g_hat.mean()),
        "anchors_detail": [
            {
                "episode": int(anchors.episode[i]),
                "t": int(anchors.t[i]),
                "g_hat": float(anchors.g_hat[i]),
                "q_prior_mean": float(prior.q[i].mean()),
                "good_frac": per_good[i],
                "bad_ent": per_ent[i],
            }
            for i in range(len(anchors))
        ],
        "sharpening": sharp,
    }


# -- the command --------------------------------------------------------------------


def _steps(text: str) -> list[int] | str:
    if text.strip() == "all":
        return "all"
    try:
        return [int(s) for s in text.split(",") if s.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"expected comma-separated integer steps, got {text!r}"
        ) from None


def add_arguments(p: argparse.ArgumentParser) -> None:
    """Adds the `analyze` options to `p`."""
    p.add_argument(
        "--run", dest="run_dir", default=None, metavar="OUT",
        help="a `dice-rl finetune` folder: its last checkpoint (state.json) and demos.pb, "
        "served by a local server that reads OUT/server/checkpoints (nothing is written there)",
    )  # fmt: skip
    p.add_argument("--server", default=None, help="host:port of a running `dice serve`")
    p.add_argument("--agent", default=None, help="id of an agent on --server")
    p.add_argument(
        "--checkpoint", default=None,
        help="a saved checkpoint to load as a new agent (on --server; with --run, one of the "
        "run's, default its last)",
    )  # fmt: skip
    p.add_argument("--demos", default=None, help="demo file (.pb or .hdf5): the anchors")
    p.add_argument("--alpha", type=float, default=ALPHA, help="good if Q >= alpha * G_hat")
    p.add_argument("--k", type=int, default=16, help="latents per anchor")
    p.add_argument("--anchors", type=int, default=128, help="most anchors")
    p.add_argument("--anchor-every", type=int, default=5, help="every N-th demo state")
    p.add_argument("--seed", type=int, default=0, help="anchor, latent and act seed")
    p.add_argument("--no-critic", action="store_true", help="skip the critic metrics")
    p.add_argument(
        "--checkpoints", type=_steps, default=None, metavar="STEPS",
        help="pretraining steps to sweep with rollouts, e.g. 1000,2000, or all (a freshly "
        "pretrained agent only)",
    )  # fmt: skip
    p.add_argument(
        "--task", default=None,
        help="the sweep's and the contraction's env: a task id (default for the contraction "
        "with --run: the run's task)",
    )  # fmt: skip
    p.add_argument(
        "--env-endpoint", action="append", default=[], metavar="ADDR",
        help="the sweep's env: an Env service (repeatable, one env each) instead of --task",
    )  # fmt: skip
    p.add_argument("--num-envs", type=int, default=1, help="--task envs for the sweep")
    p.add_argument("--reset-seeds", type=int, default=10, help="sweep initial states")
    p.add_argument("--rollouts", type=int, default=8, help="prior-only episodes per reset seed")
    p.add_argument(
        "--contraction-pairs", type=int, default=0, metavar="N",
        help="contraction analysis: N pairs of rollouts from nearby starts per policy (0: off; "
        "a robosuite task)",
    )  # fmt: skip
    p.add_argument(
        "--contraction-delta", type=float, default=CONTRACTION_DELTA, metavar="STD",
        help="std of the start perturbation (rad on the arm joints and object yaw, m on the "
        "object x, y)",
    )  # fmt: skip
    p.add_argument(
        "--contraction-steps", type=int, default=None, metavar="T",
        help="env steps per contraction rollout (default: the task's horizon)",
    )  # fmt: skip
    p.add_argument(
        "--contraction-policies", default=",".join(CONTRACTION_POLICIES), metavar="NAMES",
        help="comma-separated contraction policies (default all: %(default)s)",
    )  # fmt: skip
    p.add_argument(
        "--contraction-bounds", choices=BOUNDS, default="agent",
        help="what normalises the contraction distance: the agent's observation bounds "
        "(raw observations while it reports none; the default), the demos' min / max, or raw",
    )  # fmt: skip
    p.add_argument(
        "--contraction-expert-noise", type=float, default=0.0, metavar="STD",
        help="the scripted expert's action noise in the contraction (default 0: clean)",
    )  # fmt: skip
    p.add_argument("--out", default=None, help="output folder (default RUN/analysis with --run)")
    p.add_argument("--server-threads", type=int, default=1, help="--run's local server threads")
    p.add_argument("--quiet", action="store_true", help="no progress bars")


def run(args: argparse.Namespace) -> int:
    """Runs `dice-rl analyze`; prints one JSON summary line; returns the exit status."""
    import json

    _check_number(args.alpha, "--alpha")
    for name in ("k", "anchors", "anchor_every", "reset_seeds", "rollouts", "num_envs"):
        _check_int(getattr(args, name), "--" + name.replace("_", "-"))
    if not (args.run_dir or args.agent or args.checkpoint):
        raise ValueError("--run / --agent / --checkpoint: give one (which agent to analyse)")
    if args.agent and (args.run_dir or args.checkpoint):
        raise ValueError("--agent: not with --run or --checkpoint (they load a checkpoint)")
    if args.run_dir and args.server:
        raise ValueError("--server: not with --run (a local server reads the run's checkpoints)")
    if not args.run_dir and not args.server:
        raise ValueError("--server: required with --agent or --checkpoint")
    if args.checkpoints is not None and not (args.task or args.env_endpoint):
        raise ValueError("--checkpoints: the sweep needs --task or --env-endpoint")
    pairs = _check_int(args.contraction_pairs, "--contraction-pairs", 0)
    run_dir = Path(args.run_dir) if args.run_dir else None
    checkpoint = args.checkpoint
    demo_path = args.demos
    task = args.task
    if run_dir is not None:
        state_file = run_dir / "state.json"
        if not state_file.is_file():
            raise ValueError(f"--run: {state_file} not found")
        state = json.loads(state_file.read_text())
        checkpoint = checkpoint or state["checkpoint"]
        demo_path = demo_path or os.fspath(run_dir / "demos.pb")
        task = task or state.get("task")
    options: dict[str, Any] | None = None
    if pairs:
        if not task:
            raise ValueError(
                "--contraction-pairs: needs --task (or a --run whose state.json names its "
                "task): the contraction perturbs a local simulator, not an --env-endpoint"
            )
        names = [s.strip() for s in args.contraction_policies.split(",") if s.strip()]
        options = {
            "task": task, "pairs": pairs,
            "delta": _check_number(args.contraction_delta, "--contraction-delta", positive=True),
            "steps": None if args.contraction_steps is None
            else _check_int(args.contraction_steps, "--contraction-steps"),
            "policies": _check_policies(names, "--contraction-policies"),
            "expert_noise": _check_number(
                args.contraction_expert_noise, "--contraction-expert-noise"
            ),
            "bounds": args.contraction_bounds,
        }  # fmt: skip
    out = Path(args.out) if args.out else (run_dir / "analysis" if run_dir else None)
    if out is None:
        raise ValueError("--out: required without --run")
    demos = None
    if not args.no_critic:
        demos = _read_demos(demo_path)
    elif pairs and args.contraction_bounds == "demos":
        if demo_path is None:
            raise ValueError("--contraction-bounds: 'demos' needs --demos (or --run's demos.pb)")
        demos = _read_demos(demo_path)  # the contraction's distance bounds
    cleanup: list[Callable[[], None]] = []
    try:
        address = args.server
        creds = Credentials.from_env() if address else None
        if address is None:
            assert run_dir is not None and checkpoint
            address = _local_server(run_dir, checkpoint, args.server_threads, cleanup)
        if args.agent:
            agent = Agent(address, args.agent, credentials=creds)
            cleanup.append(agent.close)
        else:
            agent = Agent.create(address, checkpoint=checkpoint, credentials=creds)
            cleanup.append(agent.delete)
        envs = _sweep_envs(args, agent) if args.checkpoints is not None else None
        if envs is not None:
            cleanup.append(envs.close)
        try:
            result = analyze(
                agent, demos, out=out, alpha=args.alpha, k=args.k, max_anchors=args.anchors,
                anchor_every=args.anchor_every, seed=args.seed, critic=not args.no_critic,
                checkpoints=args.checkpoints, envs=envs, reset_seeds=args.reset_seeds,
                rollouts=args.rollouts, progress=not args.quiet,
                title=checkpoint or args.agent or "", contraction_options=options,
            )  # fmt: skip
        except ValueError as err:
            # The API names its arguments; the command names its flags.
            name, sep, rest = str(err).partition(": ")
            flag = _FLAGS.get(name)
            raise (ValueError(f"{flag}: {rest}") if sep and flag else err) from None
    finally:
        for fn in reversed(cleanup):
            fn()
    summary: dict[str, Any] = {"out": os.fspath(out)}
    if "critic" in result:
        c = result["critic"]
        summary.update({k: c[k] for k in ("good_cov", "bad_cov", "bad_ent", "bad_ent_anchors")})
        summary["sharpening_correlation"] = c["sharpening"]["correlation"]
    if "sweep" in result:
        summary["sweep"] = [
            {k: r[k] for k in ("step", "good_cov", "bad_cov", "bad_ent")}
            for r in result["sweep"]["checkpoints"]
        ]
    if "contraction" in result:
        summary["contraction"] = _contraction_summary(result["contraction"])
    print(json.dumps(summary), flush=True)
    return 0


_FLAGS = {
    "checkpoints": "--checkpoints", "reset_seeds": "--reset-seeds", "rollouts": "--rollouts",
    "alpha": "--alpha", "k": "--k", "anchors": "--anchors", "anchor_every": "--anchor-every",
    "seed": "--seed", "demos": "--demos", "task": "--task", "pairs": "--contraction-pairs",
    "delta": "--contraction-delta", "steps": "--contraction-steps",
    "policies": "--contraction-policies", "expert_noise": "--contraction-expert-noise",
    "bounds": "--contraction-bounds",
}  # fmt: skip


def _contraction_summary(part: Mapping[str, Any]) -> dict[str, Any]:
    """Per policy the median c(t) at the last t some pair reaches, with that t and count."""
    out: dict[str, Any] = {}
    for name, rec in part["policies"].items():
        reached = [t for t, n in enumerate(rec["count"]) if n > 0]
        t = reached[-1] if reached else None
        out[name] = {
            "t": t, "median": None if t is None else rec["median"][t],
            "count": 0 if t is None else rec["count"][t],
        }  # fmt: skip
    return out


def _read_demos(path: str | None) -> list[Episode]:
    if path is None:
        raise ValueError("--demos: required for the critic metrics (or --no-critic)")
    if not Path(path).is_file():
        raise ValueError(f"--demos {path}: no such file")
    from dice_rl.robomimic import is_hdf5, read_hdf5

    return list(read_hdf5(path)[0] if is_hdf5(path) else load_episodes(path))


def _local_server(run_dir: Path, checkpoint: str, threads: int, cleanup: list[Any]) -> str:
    """A local server on a temporary data dir whose `checkpoints/NAME` links to the run's.

    The run's folder is only read.
    """
    from dice_rl.server import launch_server

    source = (run_dir / "server" / "checkpoints" / checkpoint).resolve()
    if not source.is_dir():
        raise ValueError(f"--run: checkpoint {checkpoint!r} not found at {source}")
    tmp = tempfile.TemporaryDirectory(prefix="dice-analyze-")
    cleanup.append(tmp.cleanup)
    data = Path(tmp.name)
    (data / "checkpoints").mkdir()
    (data / "checkpoints" / checkpoint).symlink_to(source, target_is_directory=True)
    log = open(data / "server.log", "a")  # noqa: SIM115 - closed by `cleanup`
    cleanup.append(log.close)
    server = launch_server(data, threads=threads, stderr=log)
    cleanup.append(server.close)
    return server.address


def _sweep_envs(args: argparse.Namespace, agent: Agent) -> Any:
    import gymnasium as gym

    mode = gym.vector.AutoresetMode.SAME_STEP
    if args.env_endpoint:
        from dice_rl.env_server import RemoteEnv

        fns = [lambda a=a: RemoteEnv(a) for a in args.env_endpoint]
        return gym.vector.SyncVectorEnv(fns, autoreset_mode=mode)
    from dice_rl import finetune, tasks

    tasks.check_task(args.task, "--task")
    return finetune._make_envs(args.task, args.num_envs, args.num_envs > 1)

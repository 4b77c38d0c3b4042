"""Plain-PyTorch reference timing of one DICE-RL gradient step on CPU.

Two styles of the same step (ALGORITHM.md, "One gradient step"):
  authors  critics in an nn.ModuleList looped in Python, a fresh prior call per use
           (4096 actor + 1024 target + 256 unused = 5,376 ODE samples), critic grads
           computed during the actor backward, an extra no-grad logging pass;
  batched  one ensemble module with stacked [E, in, out] weights (torch.baddbmm), one
           prior call for all 5,120 candidates, critic frozen during the actor pass.
`--cache on` replaces the ODE by a precomputed proposal bank (M=32 per stored state).
`--precision bf16` runs the step (and acting) under plain `torch.autocast("cpu",
torch.bfloat16)`: GEMMs in bf16, LayerNorm and losses in f32, weights and Adam in f32 (the
baseline for the Rust learner's `learner.precision = "bf16"`).
Batched rows also time best-of-16 acting for 1 and 64 states.

    .venv/bin/python bench/torch_reference.py --configs cpu-small --steps 5 --json
"""

from __future__ import annotations

import argparse
import contextlib
import copy
import json
import math
import os
import statistics
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor, nn

# Shapes: robomimic Can, state observations (paper appendix).
OBS_DIM, ACT_DIM, HORIZON = 23, 7, 4
CHUNK = HORIZON * ACT_DIM  # flattened action chunk h*A
BATCH = 256  # transitions per gradient step
K_ACTOR = 16  # latents per state for the actor loss and best-of-N
K_TARGET = 4  # next-state latents for the TD target
GAMMA, N_STEP = 0.99, 3  # per-chunk discount, n-step (Can)
TAU = 0.01  # Polyak rate of the target critics
LR, WEIGHT_DECAY, CLIP_NORM = 1e-4, 1e-5, 1.0
BETA, FILTER_EPS = 50.0, -0.5  # BC weight and filter margin
# Prior: time-modulated residual MLP, forward Euler on a uniform grid.
PRIOR_WIDTH, PRIOR_BLOCKS, TEMB_DIM, ODE_STEPS = 512, 4, 64, 10
BANK_M = 32  # cached proposals per stored state


@dataclass(frozen=True)
class BenchConfig:
    name: str
    hidden: int
    ensemble: int


CONFIGS = {
    c.name: c
    for c in (
        BenchConfig("cpu-small", 256, 2),
        BenchConfig("cpu-ens", 256, 10),
        BenchConfig("paper", 1024, 10),
    )
}


# ---------------------------------------------------------------- networks
def sinusoidal_embedding(t: Tensor, dim: int = TEMB_DIM) -> Tensor:
    half = dim // 2
    freqs = 1000.0 * torch.exp(-math.log(10000.0) * torch.arange(half) / half)
    args = t[:, None] * freqs[None]
    return torch.cat([args.sin(), args.cos()], dim=-1)


class PriorBlock(nn.Module):
    def __init__(self) -> None:
        super().__init__()
        self.time = nn.Linear(TEMB_DIM, PRIOR_WIDTH)
        self.norm = nn.LayerNorm(PRIOR_WIDTH)
        self.up = nn.Linear(PRIOR_WIDTH, 4 * PRIOR_WIDTH)
        self.down = nn.Linear(4 * PRIOR_WIDTH, PRIOR_WIDTH)

    def forward(self, h: Tensor, temb: Tensor) -> Tensor:
        u = self.norm(h + self.time(temb))
        return h + self.down(F.gelu(self.up(u)))


class FlowPrior(nn.Module):
    """Frozen flow-matching prior: velocity v(x_t, obs, t), sampled from x_0 = z."""

    def __init__(self) -> None:
        super().__init__()
        self.time_mlp = nn.Linear(TEMB_DIM, TEMB_DIM)
        self.inp = nn.Linear(CHUNK + OBS_DIM, PRIOR_WIDTH)
        self.blocks = nn.ModuleList(PriorBlock() for _ in range(PRIOR_BLOCKS))
        self.out_norm = nn.LayerNorm(PRIOR_WIDTH)
        self.out = nn.Linear(PRIOR_WIDTH, CHUNK)
        # Real checkpoints zero-initialise `out`; the bench keeps the small default
        # random init so the ODE does move its samples.
        self.requires_grad_(False)

    def velocity(self, x: Tensor, obs: Tensor, t: Tensor) -> Tensor:
        temb = F.gelu(self.time_mlp(sinusoidal_embedding(t)))
        h = self.inp(torch.cat([x, obs], dim=-1))
        for block in self.blocks:
            h = block(h, temb)
        return self.out(self.out_norm(h))

    @torch.no_grad()
    def sample(self, obs: Tensor, z: Tensor) -> Tensor:
        x, dt = z, 1.0 / ODE_STEPS
        for i in range(ODE_STEPS):
            x = x + dt * self.velocity(x, obs, torch.full((1,), i * dt))
        return x


def mlp(in_dim: int, hidden: int, out_dim: int) -> nn.Sequential:
    layers: list[nn.Module] = []
    for d in (in_dim, hidden, hidden):
        layers += [nn.Linear(d, hidden), nn.LayerNorm(hidden), nn.GELU()]
    return nn.Sequential(*layers, nn.Linear(hidden, out_dim))


class Actor(nn.Module):
    """Residual actor r(s, z) on [obs, flatten(z)]."""

    def __init__(self, hidden: int) -> None:
        super().__init__()
        self.net = mlp(OBS_DIM + CHUNK, hidden, CHUNK)

    def forward(self, obs: Tensor, z: Tensor) -> Tensor:
        return self.net(torch.cat([obs, z], dim=-1))


class LoopedEnsemble(nn.Module):
    """Authors' style: one MLP per head, looped in Python. Returns q [E, N]."""

    def __init__(self, n: int, hidden: int) -> None:
        super().__init__()
        self.heads = nn.ModuleList(mlp(OBS_DIM + CHUNK, hidden, 1) for _ in range(n))

    def forward(self, obs: Tensor, chunk: Tensor) -> Tensor:
        x = torch.cat([obs, chunk], dim=-1)
        return torch.stack([head(x).squeeze(-1) for head in self.heads])


def stack_heads(
    source: LoopedEnsemble, kind: type, attr: str, view: Callable[[Tensor], Tensor]
) -> nn.ParameterList:
    """One parameter of each `kind` layer, stacked over heads: a leading E axis."""
    per_head = [
        [getattr(m, attr) for m in h if isinstance(m, kind)] for h in source.heads
    ]
    return nn.ParameterList(
        nn.Parameter(torch.stack([view(t.detach()) for t in ts]).contiguous())
        for ts in zip(*per_head, strict=True)
    )


class StackedEnsemble(nn.Module):
    """All heads at once: weights [E, in, out], one baddbmm per layer. q [E, N]."""

    def __init__(self, source: LoopedEnsemble) -> None:
        super().__init__()  # same initial weights as `source`, so the styles agree
        self.w = stack_heads(source, nn.Linear, "weight", lambda t: t.T)  # [E,in,out]
        self.b = stack_heads(source, nn.Linear, "bias", lambda t: t[None])  # [E,1,out]
        self.ln_w = stack_heads(source, nn.LayerNorm, "weight", lambda t: t[None])
        self.ln_b = stack_heads(source, nn.LayerNorm, "bias", lambda t: t[None])

    def forward(self, obs: Tensor, chunk: Tensor) -> Tensor:
        x = torch.cat([obs, chunk], dim=-1).expand(len(self.w[0]), -1, -1)
        for j in range(len(self.ln_w)):
            x = torch.baddbmm(self.b[j], x, self.w[j])
            x = F.layer_norm(x, x.shape[-1:])
            x = F.gelu(torch.addcmul(self.ln_b[j], x, self.ln_w[j]))
        return torch.baddbmm(self.b[-1], x, self.w[-1]).squeeze(-1)


# ---------------------------------------------------------------- data
@dataclass
class Batch:
    obs_idx: Tensor  # [B] index of s into the state pool (and the bank)
    next_idx: Tensor  # [B] index of s'
    obs: Tensor  # [B, obs]
    next_obs: Tensor  # [B, obs]
    action: Tensor  # [B, h*A] buffer chunk
    nstep_return: Tensor  # [B] sum_j gamma^j R
    discount: Tensor  # [B] gamma^n (1 - done)
    mc_return: Tensor  # [B] G_hat(s)


@dataclass
class ProposalBank:
    z: Tensor  # [P, M, h*A] latents
    actions: Tensor  # [P, M, h*A] prior(s, z)


def make_batches(states: Tensor, n: int, gen: torch.Generator) -> list[Batch]:
    """Synthetic transitions over a pool of stored states (sparse rewards, 5% done)."""
    out = []
    for _ in range(n):
        i, j = torch.randint(len(states), (2, BATCH), generator=gen)
        rand = torch.rand(4, BATCH, generator=gen)
        action = torch.rand(BATCH, CHUNK, generator=gen) * 2 - 1
        discount = GAMMA**N_STEP * (rand[2] > 0.05).float()
        out.append(
            Batch(i, j, states[i], states[j], action, 3 * rand[0], discount, rand[1])
        )
    return out


def adam(net: nn.Module) -> torch.optim.Adam:
    return torch.optim.Adam(net.parameters(), lr=LR, weight_decay=WEIGHT_DECAY)


def actor_loss(
    q_cur: Tensor,
    q_pre: Tensor,
    q_buf: Tensor,
    a_cur: Tensor,
    a_pre: Tensor,
    mc: Tensor,
) -> Tensor:
    """-mean(q_cur) / mean|q_cur| + beta * mean((1 - F) * mean_hA (a_cur - a_pre)^2)."""
    rl_loss = -q_cur.mean() / q_cur.abs().mean().detach()
    keep_rl = (q_cur.detach() > q_pre) & (q_buf - mc < FILTER_EPS)  # F: BC dropped
    bc = ((a_cur - a_pre) ** 2).mean(dim=-1)
    return rl_loss + BETA * ((1.0 - keep_rl.float()) * bc).mean()


# ---------------------------------------------------------------- ALGO LOGIC
class Learner:
    def __init__(
        self,
        cfg: BenchConfig,
        style: str,
        prior: FlowPrior,
        bank: ProposalBank | None,
        seed: int,
    ) -> None:
        torch.manual_seed(seed)
        self.style, self.prior, self.bank = style, prior, bank
        self.actor = Actor(cfg.hidden)
        looped = LoopedEnsemble(cfg.ensemble, cfg.hidden)
        stacked = style == "batched"
        self.critic: nn.Module = StackedEnsemble(looped) if stacked else looped
        self.target = copy.deepcopy(self.critic).requires_grad_(False)
        self.actor_opt, self.critic_opt = adam(self.actor), adam(self.critic)
        self.prior_s = 0.0  # wall time spent inside prior.sample

    def sample_prior(self, obs: Tensor, z: Tensor) -> Tensor:
        t0 = time.perf_counter()
        a = self.prior.sample(obs, z)
        self.prior_s += time.perf_counter() - t0
        return a

    def proposals(self, states: Tensor, idx: Tensor, k: int) -> tuple[Tensor, Tensor]:
        """k (z, prior(s, z)) pairs per state, state-major: fresh ODE or bank lookup."""
        if self.bank is not None:
            pick = torch.rand(len(idx), BANK_M).argsort(dim=1)[:, :k]
            rows = idx[:, None]
            z, a_pre = self.bank.z[rows, pick], self.bank.actions[rows, pick]
            return z.flatten(0, 1), a_pre.flatten(0, 1)
        z = torch.randn(len(states) * k, CHUNK)
        return z, self.sample_prior(states.repeat_interleave(k, 0), z)

    def optimise(
        self, opt: torch.optim.Optimizer, net: nn.Module, loss: Tensor
    ) -> None:
        opt.zero_grad()
        loss.backward()
        nn.utils.clip_grad_norm_(net.parameters(), CLIP_NORM)
        opt.step()

    def critic_update(self, b: Batch, y: Tensor) -> None:
        q = self.critic(b.obs, b.action)  # [E, B] on the buffer chunk
        self.optimise(self.critic_opt, self.critic, ((q - y) ** 2).mean(dim=1).sum())

    @torch.no_grad()
    def polyak(self) -> None:
        pairs = zip(self.target.parameters(), self.critic.parameters(), strict=True)
        for tp, p in pairs:
            tp.mul_(1.0 - TAU).add_(p, alpha=TAU)

    def step_authors(self, b: Batch) -> None:
        s2 = b.next_obs.repeat_interleave(K_TARGET, 0)
        with torch.no_grad():
            z2, a2_pre = self.proposals(b.next_obs, b.next_idx, K_TARGET)
            a2 = a2_pre + self.actor(s2, z2)
            next_q = self.target(s2, a2).min(0).values.view(BATCH, K_TARGET).mean(1)
            y = b.nstep_return + b.discount * next_q
        # Actor first, against the pre-update critic; critic params still require grad.
        s = b.obs.repeat_interleave(K_ACTOR, 0)
        z, a_pre = self.proposals(b.obs, b.obs_idx, K_ACTOR)
        a_cur = a_pre + self.actor(s, z)
        q_cur = self.critic(s, a_cur).min(0).values
        with torch.no_grad():
            q_pre = self.critic(s, a_pre).min(0).values
            q_buf = self.critic(b.obs, b.action).min(0).values
            z1, a1_pre = self.proposals(b.obs, b.obs_idx, 1)  # unused action sample
            _ = a1_pre + self.actor(b.obs, z1)
        q_buf, mc = (t.repeat_interleave(K_ACTOR) for t in (q_buf, b.mc_return))
        loss = actor_loss(q_cur, q_pre, q_buf, a_cur, a_pre, mc)
        self.optimise(self.actor_opt, self.actor, loss)
        self.critic_opt.zero_grad()  # drop the critic grads the actor backward made
        with torch.no_grad():
            _ = self.critic(s, a_cur.detach()).mean()  # logging pass
        self.critic_update(b, y)
        self.polyak()

    def step_batched(self, b: Batch) -> None:
        s = b.obs.repeat_interleave(K_ACTOR, 0)
        s2 = b.next_obs.repeat_interleave(K_TARGET, 0)
        if self.bank is not None:
            z, a_pre = self.proposals(b.obs, b.obs_idx, K_ACTOR)
            z2, a2_pre = self.proposals(b.next_obs, b.next_idx, K_TARGET)
        else:  # one ODE call for all 4096 + 1024 candidates
            z, z2 = torch.randn(len(s), CHUNK), torch.randn(len(s2), CHUNK)
            a_all = self.sample_prior(torch.cat([s, s2]), torch.cat([z, z2]))
            a_pre, a2_pre = a_all.split([len(s), len(s2)])
        with torch.no_grad():
            a2 = a2_pre + self.actor(s2, z2)
            next_q = self.target(s2, a2).min(0).values.view(BATCH, K_TARGET).mean(1)
            y = b.nstep_return + b.discount * next_q
            q_ref = self.critic(torch.cat([s, b.obs]), torch.cat([a_pre, b.action]))
            q_pre, q_buf = q_ref.min(0).values.split([len(s), BATCH])
        # Actor first, against the pre-update critic, which is frozen for this pass.
        self.critic.requires_grad_(False)
        a_cur = a_pre + self.actor(s, z)
        q_cur = self.critic(s, a_cur).min(0).values
        q_buf, mc = (t.repeat_interleave(K_ACTOR) for t in (q_buf, b.mc_return))
        loss = actor_loss(q_cur, q_pre, q_buf, a_cur, a_pre, mc)
        self.optimise(self.actor_opt, self.actor, loss)
        self.critic.requires_grad_(True)
        self.critic_update(b, y)
        self.polyak()

    def step(self, b: Batch) -> None:
        (self.step_authors if self.style == "authors" else self.step_batched)(b)

    @torch.no_grad()
    def best_of_n(self, obs: Tensor) -> Tensor:
        s = obs.repeat_interleave(K_ACTOR, 0)
        z = torch.randn(len(s), CHUNK)
        a = (self.prior.sample(s, z) + self.actor(s, z)).view(len(obs), K_ACTOR, CHUNK)
        q = self.critic(s, a.flatten(0, 1)).min(0).values.view(len(obs), K_ACTOR)
        return a[torch.arange(len(obs)), q.argmax(1)]


# ---------------------------------------------------------------- TRY NOT TO MODIFY
def time_ms(fn: Callable[[], object], repeats: int) -> list[float]:
    out = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        out.append((time.perf_counter() - t0) * 1e3)
    return out


def precision_context(precision: str) -> contextlib.AbstractContextManager[object]:
    """Plain CPU autocast to bf16, or nothing for f32."""
    if precision == "bf16":
        return torch.autocast("cpu", dtype=torch.bfloat16)
    return contextlib.nullcontext()


def bench_one(
    cfg: BenchConfig,
    style: str,
    cache: bool,
    steps: int,
    prior: FlowPrior,
    bank: ProposalBank,
    states: Tensor,
    seed: int,
    precision: str = "f32",
) -> dict[str, object]:
    learner = Learner(cfg, style, prior, bank if cache else None, seed)
    batches = make_batches(states, steps + 1, torch.Generator().manual_seed(seed + 1))

    def step(b: Batch) -> None:
        with precision_context(precision):
            learner.step(b)

    def act(obs: Tensor) -> None:
        with precision_context(precision):
            learner.best_of_n(obs)

    step(batches[0])  # warm-up
    learner.prior_s = 0.0
    times = [time_ms(lambda b=b: step(b), 1)[0] for b in batches[1:]]
    median = statistics.median(times)
    row: dict[str, object] = {
        "impl": f"torch-{style}",
        "config": cfg.name,
        "hidden": cfg.hidden,
        "ensemble": cfg.ensemble,
        "cache": cache,
        "precision": precision,
        "steps": steps,
        "step_ms_median": round(median, 3),
        "step_ms_min": round(min(times), 3),
        "steps_per_s": round(1e3 / median, 4),
        "prior_share": round(learner.prior_s * 1e3 / sum(times), 4),
        "threads": torch.get_num_threads(),
        "load_avg_1m": round(os.getloadavg()[0], 2),  # >threads: timings contended
    }
    if style == "batched":
        for n in (1, 64):
            obs = states[:n]
            act(obs)  # warm-up
            act_ms = time_ms(lambda o=obs: act(o), 20 if n == 1 else 3)
            row[f"act_ms_{n}"] = round(statistics.median(act_ms), 3)
    return row


def main() -> None:
    p = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument(
        "--configs",
        default="cpu-small,cpu-ens,paper",
        help="comma list of " + ",".join(CONFIGS),
    )
    p.add_argument("--style", choices=["authors", "batched", "both"], default="both")
    p.add_argument(
        "--cache",
        nargs="?",
        const="on",
        choices=["off", "on", "both"],
        default="off",
        help="prior proposals from a precomputed bank (bare --cache = on)",
    )
    p.add_argument(
        "--precision",
        choices=["f32", "bf16", "both"],
        default="f32",
        help="bf16: the step under torch.autocast (CPU, bfloat16)",
    )
    p.add_argument("--steps", type=int, default=5, help="timed steps after 1 warm-up")
    p.add_argument(
        "--paper-steps", type=int, default=2, help="timed steps for the paper config"
    )
    p.add_argument(
        "--bank-states", type=int, default=256, help="stored states in the pool/bank"
    )
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--json", action="store_true", help="one JSON object per line")
    args = p.parse_args()
    configs = [CONFIGS[c] for c in args.configs.split(",")]
    styles = ["authors", "batched"] if args.style == "both" else [args.style]
    caches = {"off": [False], "on": [True], "both": [False, True]}[args.cache]
    precisions = ["f32", "bf16"] if args.precision == "both" else [args.precision]
    torch.set_num_threads(args.threads)
    log = sys.stderr if args.json else sys.stdout

    torch.manual_seed(args.seed)
    prior = FlowPrior().eval()
    n_params = sum(t.numel() for t in prior.parameters())
    print(
        f"prior parameters: {n_params:,} ({n_params / 1e6:.2f}M)", file=log, flush=True
    )
    gen = torch.Generator().manual_seed(args.seed)
    states = torch.rand(args.bank_states, OBS_DIM, generator=gen) * 2 - 1
    bank = ProposalBank(torch.empty(0), torch.empty(0))
    if True in caches:
        t0 = time.perf_counter()
        z = torch.randn(args.bank_states, BANK_M, CHUNK, generator=gen)
        a = prior.sample(states.repeat_interleave(BANK_M, 0), z.flatten(0, 1))
        bank = ProposalBank(z, a.view_as(z))
        dt = time.perf_counter() - t0
        print(f"bank: {len(a)} proposals in {dt:.1f}s", file=log, flush=True)

    seed = args.seed
    for cfg in configs:
        steps = args.paper_steps if cfg.name == "paper" else args.steps
        for style in styles:
            for cache in caches:
                for precision in precisions:
                    row = bench_one(
                        cfg, style, cache, steps, prior, bank, states, seed, precision
                    )
                    if args.json:
                        print(json.dumps(row), flush=True)
                    else:
                        print(" ".join(f"{k}={v}" for k, v in row.items()), flush=True)


if __name__ == "__main__":
    main()

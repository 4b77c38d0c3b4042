"""`dice_rl.evaluation`: an episode's outcome is a function of its seed and the weights.

A scripted stand-in for the agent (the Lift controller of test_video_tensorboard.py, its
noise taken from the latents each act request carries) drives the real evaluation code on
robosuite Lift. The same episodes come out the same with 1, 2 or 3 envs, though the envs
hand episodes on in a different order and share act calls differently; a longer
evaluation starts with the shorter one. A real agent acting from given latents is tested
in test_priors.py.
"""

from __future__ import annotations

import functools

import gymnasium as gym
import numpy as np
import pytest

from dice_rl import evaluation
from dice_rl import finetune as ft

from conftest import LIFT_HORIZON as HORIZON
from conftest import LiftController


def _envs(n: int, mode: str = "SameStep") -> gym.vector.VectorEnv:
    make = functools.partial(ft._quiet_env, "robosuite/lift", horizon=HORIZON)
    return gym.vector.SyncVectorEnv([make] * n, autoreset_mode=gym.vector.AutoresetMode(mode))


class Counting(LiftController):
    """The Lift controller, counting the states of each act call."""

    def __init__(self, noise: float) -> None:
        super().__init__(noise)
        self.rows: list[int] = []

    def act(self, obs: np.ndarray, **kwargs: object) -> object:
        self.rows.append(len(obs))
        return super().act(obs, **kwargs)


@pytest.mark.parametrize(
    ("n_envs", "mode"), [(2, "SameStep"), (3, "SameStep"), (2, "NextStep"), (2, "Disabled")]
)
def test_episodes_do_not_depend_on_the_number_of_envs(n_envs: int, mode: str) -> None:
    episodes = 6
    one = _envs(1)
    many = _envs(n_envs, mode)
    try:
        alone, alone_actions = evaluation.evaluate_recorded(
            Counting(0.1),  # type: ignore[arg-type]
            one, "best_of_n", episodes, episodes,
        )  # fmt: skip
        agent = Counting(0.1)
        shared, shared_actions = evaluation.evaluate_recorded(
            agent,  # type: ignore[arg-type]
            many, "best_of_n", episodes, episodes,
        )  # fmt: skip
        # Some act calls carried several envs' states: the latents did not come per call.
        assert max(agent.rows) > 1
        assert 0 < alone.sum() < episodes, f"want both outcomes on these seeds: {alone}"
        assert shared.tolist() == alone.tolist()
        for i, (a, b) in enumerate(zip(alone_actions, shared_actions, strict=True)):
            assert a.shape == b.shape and np.array_equal(a, b), f"episode {i} differs"
        # Three episodes are the first three of six.
        first, _ = evaluation.evaluate_recorded(
            Counting(0.1),  # type: ignore[arg-type]
            many, "best_of_n", 3, 0,
        )  # fmt: skip
        assert first.tolist() == alone[:3].tolist()
    finally:
        one.close()
        many.close()


def test_episode_noise_is_a_pure_function_of_seed_and_call() -> None:
    a = evaluation.episode_noise(1_000_000, 3, 16, 4, 7)
    assert a.shape == (16, 4, 7) and a.dtype == np.float32
    assert np.array_equal(a, evaluation.episode_noise(1_000_000, 3, 16, 4, 7))
    assert not np.array_equal(a, evaluation.episode_noise(1_000_000, 4, 16, 4, 7))
    assert not np.array_equal(a, evaluation.episode_noise(1_000_001, 3, 16, 4, 7))
    # K candidates are the first K of more: best-of-4 sees best-of-16's first four.
    assert np.array_equal(a[:4], evaluation.episode_noise(1_000_000, 3, 4, 4, 7))


def test_a_wrong_action_space_is_refused() -> None:
    envs = _envs(1)
    try:
        agent = LiftController(0.0)
        agent.act_dim = 6  # type: ignore[misc]
        with pytest.raises(ValueError, match=r"envs.single_action_space: expected Box\(6,\)"):
            evaluation.evaluate_episodes(agent, envs, "best_of_n", 1)  # type: ignore[arg-type]
    finally:
        envs.close()


def test_the_sign_test_is_exact_and_two_sided() -> None:
    # Small cases by hand: 5-0 is 2 / 2^5; 1-1 and 0-0 are no evidence either way.
    assert evaluation.sign_test(5, 0) == evaluation.sign_test(0, 5) == pytest.approx(2 / 32)
    assert evaluation.sign_test(1, 1) == evaluation.sign_test(0, 0) == 1.0
    assert evaluation.sign_test(3, 1) == pytest.approx(2 * (1 + 4) / 16)
    # The splits bench/RESULTS.md reports for the demo-ratio lever.
    assert round(evaluation.sign_test(51, 34), 2) == 0.08
    assert round(evaluation.sign_test(56, 35), 3) == 0.035
    assert round(evaluation.sign_test(155, 107), 3) == 0.004
    with pytest.raises(ValueError, match="won and lost"):
        evaluation.sign_test(-1, 3)


def test_paired_counts_the_episodes_each_side_alone_solved() -> None:
    prior = [1, 0, 0, 1, 0, 1, 1, 0]
    tuned = [1, 1, 1, 0, 0, 1]  # a shorter evaluation: the first 6 episodes
    vs = evaluation.paired(prior, tuned)
    assert (vs.episodes, vs.won, vs.lost) == (6, 2, 1)
    assert (vs.a, vs.b) == (pytest.approx(3 / 6), pytest.approx(4 / 6))
    assert vs.p == evaluation.sign_test(2, 1)
    with pytest.raises(ValueError, match="no episodes"):
        evaluation.paired([], [1])

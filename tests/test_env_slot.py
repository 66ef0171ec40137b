"""Envs and libsumo's one simulation per process: an env starts SUMO at its first reset, not when made."""

from __future__ import annotations

import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import drivelog.train  # noqa: F401 - registers the ids
from drivelog.errors import SimulationBusyError

from .support import SHARED_NETWORKS

KWARGS = {"max_steps": 40, "decision_ticks": 5, "networks_dir": SHARED_NETWORKS}


def test_two_envs_can_be_made_and_the_slot_passes_from_one_to_the_other() -> None:
    first, second = gym.make("drivelog/Urban-v0", **KWARGS), gym.make("drivelog/Urban-v0", **KWARGS)
    try:
        obs, info = first.reset(seed=5)
        assert obs.shape == first.observation_space.shape and info["episode_seed"] == 5
        with pytest.raises(SimulationBusyError, match=r"close the other env first.*vectorization_mode=\"async\""):
            second.reset(seed=5)
        first.step(0)  # the first is untouched by the refusal
        first.close()
        again, _ = second.reset(seed=5)  # closing the first freed the slot
        assert np.array_equal(again, obs)
    finally:
        first.close()
        second.close()


def test_the_checker_passes_with_its_close_check() -> None:
    """``check_env``'s close check makes a second env from the spec while this one is open."""
    env = gym.make("drivelog/Urban-v0", **KWARGS)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            check_env(env.unwrapped, skip_render_check=True)
    finally:
        env.close()


def test_synchronous_vector_envs_are_made_and_their_reset_says_what_to_do() -> None:
    envs = gym.make_vec("drivelog/Urban-v0", num_envs=2, vectorization_mode="sync", **KWARGS)
    try:
        with pytest.raises(SimulationBusyError, match="one per process"):
            envs.reset(seed=1)
    finally:
        envs.close()

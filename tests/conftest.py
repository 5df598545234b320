"""Shared fixtures: a scripted inverted-pendulum expert and its demonstrations."""
import os

os.environ.setdefault("JAX_PLATFORMS", "cpu")

import jax
import numpy as np
import pytest

from swil_jax import demos as demos_lib
from swil_jax.probe import save_goal_demos
from swil_jax.scripted import pendulum_rollout

PENDULUM_EPISODE = 200


def rollout_scripted(num_episodes: int, episode_length: int, seed: int = 0):
  """Full episodes of the scripted controller (swil_jax/scripted.py): [E, T, ...] arrays."""
  return pendulum_rollout(num_episodes, episode_length, seed=seed)


@pytest.fixture
def x64():
  """float64 for one test (or a module, through an autouse wrapper); restored after."""
  previous = jax.config.jax_enable_x64
  jax.config.update("jax_enable_x64", True)
  try:
    yield
  finally:
    jax.config.update("jax_enable_x64", previous)


@pytest.fixture(scope="session")
def pendulum_demos(tmp_path_factory) -> str:
  """A demo directory of 4 scripted inverted_pendulum episodes of 200 steps."""
  traj = rollout_scripted(4, PENDULUM_EPISODE)
  flat = jax.tree.map(lambda x: x.reshape((-1,) + x.shape[2:]), traj)
  ids = np.repeat(np.arange(4, dtype=np.int32), PENDULUM_EPISODE)
  path = tmp_path_factory.mktemp("demos") / "inverted_pendulum"
  demos_lib.save_demos(path, flat, ids, {"env": "inverted_pendulum", "backend": "positional",
                                         "produced_by": "tests/conftest.py scripted PD"})
  return str(path)


@pytest.fixture(scope="session")
def goal_demos(tmp_path_factory) -> str:
  """A demo directory of 4 scripted point_goal episodes of 50 steps (swil_jax/probe.py)."""
  return save_goal_demos(tmp_path_factory.mktemp("demos") / "point_goal")

"""Shared fixtures (scripted inverted_pendulum and point_goal demos), the persistent XLA cache,
the shared tiny SAC config and the xdist groups of `pytest -n 2 --dist loadgroup`."""
import os
from pathlib import Path

os.environ.setdefault("JAX_PLATFORMS", "cpu")

# A persistent XLA compilation cache shared by the suite and its subprocesses (they inherit
# os.environ; tests that build a clean env for a subprocess add JAX_CACHE_ENV): the CLI runs
# of one tiny config compile the same programs, and a second suite run reuses everything.
# An entry is keyed by the program's HLO, the compile options, the flags and the jax/XLA
# version, so a hit returns the executable that compiling would have produced (checked by
# hand: one tiny CLI run, cache cold vs hit, gives the same metrics.jsonl; and the second run
# of test_checkpoint_every_zero..., which must equal the first, reuses the first's programs).
# SWIL_TEST_JAX_CACHE="" turns it off; any other value is the directory to use. No size
# limit is set: jax's LRU eviction (jax_compilation_cache_max_size) needs the `filelock`
# package, and without it every cache read failed with a warning (the cache did nothing).
JAX_CACHE_DIR = os.environ.get("SWIL_TEST_JAX_CACHE",
                               str(Path(__file__).resolve().parent.parent / ".pytest_jax_cache"))
JAX_CACHE_ENV = {"JAX_COMPILATION_CACHE_DIR": JAX_CACHE_DIR,
                 "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS": "0",
                 "JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES": "0"} if JAX_CACHE_DIR else {}
# The CLI's own cache (swil_jax/cli.py: compile_cache_dir) is this one in the suite, in
# process and in subprocesses alike, never the user's default directory; "" keeps it off.
JAX_CACHE_ENV["SWIL_COMPILE_CACHE"] = JAX_CACHE_DIR
os.environ.update(JAX_CACHE_ENV)

# The suite compiles hundreds of small programs and runs most of them for a few hundred
# steps, so compiling is most of its time: XLA's CPU backend without LLVM's optimization
# passes compiles them ~35% faster (measured on two tests/test_rollout.py tests, cache off,
# this 2-core CPU: 139 s -> 87 s of CPU time) and runs them a little slower. Subprocesses
# inherit the flags; SWIL_TEST_XLA_OPT=1 keeps XLA's defaults. What a test compares (two runs,
# a run and its reference) is computed under the same flags.
FAST_COMPILE_FLAGS = ("" if os.environ.get("SWIL_TEST_XLA_OPT") == "1" else
                      "--xla_backend_optimization_level=0 --xla_llvm_disable_expensive_passes=true")
os.environ["XLA_FLAGS"] = f"{os.environ.get('XLA_FLAGS', '')} {FAST_COMPILE_FLAGS}".strip()

import jax
import numpy as np
import pytest

from swil_jax import demos as demos_lib
from swil_jax.config import EnvConfig, SACConfig, TrainConfig
from swil_jax.probe import save_goal_demos
from swil_jax.scripted import pendulum_rollout

if JAX_CACHE_DIR:   # in case jax was imported before this file (its flags read the env then)
  jax.config.update("jax_compilation_cache_dir", JAX_CACHE_DIR)
  jax.config.update("jax_persistent_cache_min_compile_time_secs", 0)
  jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)

PENDULUM_EPISODE = 200
# The plumbing tests' env (swil_jax/probe.py, pure jax.numpy): its programs compile in a fifth
# of inverted_pendulum's time; episodes of the `goal_demos` length.
GOAL_ENV = EnvConfig(name="point_goal", backend="positional", episode_length=50)

# One tiny SAC run for test_trace_count, test_policy and test_render (positional
# inverted_pendulum, 8x8 nets, 2 envs; 3 chunks of 32 env steps after a 32-step prefill,
# an evaluation and a checkpoint after each chunk). With 2 seeds, the first of the three
# files to train it compiles the programs; the others find them in the persistent cache
# (XDIST_GROUPS puts the three files on one worker, so they run one after the other).
TINY_SAC = TrainConfig(
    env=EnvConfig(name="inverted_pendulum", backend="positional", episode_length=20),
    sac=SACConfig(batch_size=16, policy_hidden=(8, 8), q_hidden=(8, 8)),
    algo="sac", num_envs=2, total_steps=128, learning_starts=32, log_every=32,
    eval_every=32, eval_episodes=1, buffer_size=128, checkpoint_every=32)

# `pytest -n 2 --dist loadgroup` (README): each file is one xdist group (its module
# fixtures are built once), apart from the files named here, which share compiled
# programs or a trained run directory and so run on one worker, in this order.
XDIST_GROUPS = {"test_policy": "tiny_sac", "test_render": "tiny_sac",
                "test_trace_count": "tiny_sac"}
# The groups in order of their measured time (experiments/results/suite_durations_cpu.txt,
# summed per group), longest first: each idle worker takes the longest group left, so the
# two finish within about one short group of each other; the rest follow in file order.
HEAVY_FIRST = ("test_mjx_checkpoint", "test_reliability", "test_arms", "tiny_sac",
               "test_learning_check", "test_sharding", "test_baselines_train", "test_rollout",
               "test_done_flag", "test_swil_options", "test_cpu_devices", "test_behaviour",
               "test_bitwise_default_xla", "test_reward", "test_data", "test_lock", "test_sac",
               "test_train", "test_baselines", "test_bc", "test_ppo", "test_noise")


def run_cli(capsys, *argv) -> tuple[int, str, str]:
  """`python -m swil_jax.train ARGV` in this process: (exit code, its stdout, its stderr),
  read through pytest's `capsys` (what was captured before the call is dropped)."""
  from swil_jax import cli
  capsys.readouterr()
  try:
    code = cli.main([str(a) for a in argv])
  except SystemExit as e:   # parser.exit on a refused command
    code = e.code
  out, err = capsys.readouterr()
  return code, out, err


def pytest_collection_modifyitems(config, items):
  """Marks each test with its xdist group and puts the HEAVY_FIRST groups first."""
  def group(item):
    name = item.module.__name__.rpartition(".")[2]
    return XDIST_GROUPS.get(name, name)
  for item in items:
    item.add_marker(pytest.mark.xdist_group(group(item)))
  rank = {g: i for i, g in enumerate(HEAVY_FIRST)}
  items.sort(key=lambda item: rank.get(group(item), len(rank)))   # stable: file order kept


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

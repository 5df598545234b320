"""A learning check that a zero or sign-flipped imitation reward cannot pass.

The inverted_pendulum checks of test_train.py also pass with the SWIL reward zeroed or
flipped (SAC's entropy bonus alone balances the pole), so they show that the trainer
runs end to end, not that SWIL imitates. Here the env is `point_goal`
(swil_jax/probe.py): a point on a rail whose env reward is high only near a target that
only the demos show. The check: the final deterministic eval reaches CHECK of the demo
return within 2256 env steps, mean over 2 vmapped seeds.

  positive control: SAC on the env reward passes it (slow-marked: SAC on the env reward is
  in the default suite as the "sac" arm of SWIL's check below);
  negative controls: the SWIL reward zeroed, and sign-flipped, fail it (slow-marked);
  SWIL with the max-sw preset (presets.PRESETS["max-sw"]: max-SW loss, 10 unbounded
  slices, nearest rule, relabelled per batch, standardized): does not pass it at this
  budget (xfail, strict, slow).
Measured on the 2-core CPU (normalized per seed, 2256 steps): SAC 0.60 / 0.70, SWIL with
the max-sw preset 0.17 / 0.18, zeroed 0.16 / 0.27, flipped 0.15 / 0.25. (These configs pin
presets.PRESETS["max-sw"], the settings those numbers were measured with.)

SWIL's own check (`probe.swil_check_config`: `--preset probe` with 128 x 128 SAC nets, 9000
env steps, the Kantorovich-potential reward on the state space): SWIL reaches SWIL_CHECK,
and the same run with its reward zeroed or sign-flipped stays at or below CONTROL_CHECK,
the imitation check's bar for its controls (docs/imitation_check.md), while SAC on the env
reward with the same seeds and SAC settings (config.ARMS["sac"]: reward factor 0, env
reward factor 1) passes SWIL_CHECK too: the four arms as one vmapped program, through the
CLI's `--controls zero,flipped,sac`. Measured (this 2-core CPU, 2 seeds, XLA's default
flags): SWIL 0.86 / 0.96, zeroed 0.44 / 0.01, flipped 0.02 / 0.02, SAC 1.07 / 1.02 (the
three-arm program of `python experiments/probe_check.py --one-program`, whose vmapped
shapes differ and so round differently: 0.98 / 0.94, 0.27 / 0.01, 0.02 / 0.02).
"""

import dataclasses
import json
import os
import subprocess
import sys

import numpy as np
import pytest

from swil_jax import config, presets, probe, train
from swil_jax.config import TrainConfig

CHECK = 0.45
SWIL_CHECK = 0.70
# A control passes at or below this mean (experiments/imitation_check.py: PASS_CONTROL).
CONTROL_CHECK = 0.40


def probe_config(demos: str, **kw) -> TrainConfig:
  return config.config_from_dict(presets.PRESETS["max-sw"],
                                 base=probe.check_config(demos, **kw))


def normalized(cfg: TrainConfig) -> np.ndarray:
  r = train.train(cfg, seeds=2)
  assert r.normalized_return is not None
  return r.normalized_return


with_scale = config.with_reward_factor


@pytest.mark.slow  # the max-sw configs' positive control; SAC on the env reward passing a
# check is in the default suite as test_ground_truth_sac_passes_the_check (the "sac" arm of
# SWIL's check program below)
def test_ground_truth_sac_passes_the_max_sw_check(goal_demos):
  norm = normalized(probe_config(goal_demos, algo="sac"))
  assert norm.mean() >= CHECK, norm


@pytest.mark.slow  # controls of a SWIL config that fails anyway; SWIL's own check below has its
# failing controls in the default suite
@pytest.mark.parametrize("scale", [0.0, -1.0], ids=["zeroed", "flipped"])
def test_swil_reward_zeroed_or_flipped_fails_the_check(goal_demos, scale):
  norm = normalized(with_scale(probe_config(goal_demos), scale))
  assert norm.mean() < CHECK, norm


@pytest.mark.slow
@pytest.mark.xfail(strict=True, reason="SWIL does not reach the check at this budget yet "
                   "(measured 0.17 / 0.18 with the max-sw preset)")
def test_swil_passes_the_check(goal_demos):
  norm = normalized(probe_config(goal_demos))
  assert norm.mean() >= CHECK, norm


ARMS = {"swil": "swil", "zeroed": "zero", "flipped": "flipped",   # ours: summary.json's
        "sac": "sac"}


@pytest.fixture(scope="module")
def swil_check_arms(goal_demos, tmp_path_factory) -> dict[str, np.ndarray]:
  """SWIL's check, its two controls and SAC on the env reward in ONE program, as a user
  runs it: `python -m swil_jax.train --config <probe.swil_check_config> --controls
  zero,flipped,sac --seeds 2` (the same 2 seeds per arm: the reward as configured, zeroed,
  sign-flipped, and reward factor 0 with env reward factor 1); {arm: [2] normalized} from
  its summary.json. One program for the four arms: the SAC reference costs a quarter more
  run time of this program (measured 122 s of CPU time in all, cold cache) instead of a
  second compilation and run (the three-arm program and a separate SAC run: about 133 s).
  A subprocess with XLA's default flags: this check is 9000 env steps of 8 runs, so run
  time dominates it, and the suite's fast-compile flags (tests/conftest.py) run it slower;
  the figures in the module docstring are these flags'."""
  tmp = tmp_path_factory.mktemp("swil_check")
  cfg_file = tmp / "check.json"
  cfg_file.write_text(json.dumps(dataclasses.asdict(probe.swil_check_config(goal_demos))))
  env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
  env.update(JAX_PLATFORMS="cpu")
  p = subprocess.run([sys.executable, "-m", "swil_jax.train", "--config", str(cfg_file),
                      "--controls", "zero,flipped,sac", "--seeds", "2", "--out", str(tmp / "run"),
                      "--no-progress"], capture_output=True, text=True, timeout=900, env=env)
  assert p.returncode == 0, p.stderr[-3000:]
  arms = json.loads((tmp / "run" / "summary.json").read_text())["arms"]
  assert list(arms) == list(ARMS.values()), list(arms)
  return {name: np.asarray(arms[ours]["normalized_return_per_seed"])
          for name, ours in ARMS.items()}


def test_swil_potential_reward_passes_its_check(swil_check_arms):
  norm = swil_check_arms["swil"]
  assert norm.mean() >= SWIL_CHECK, norm


def test_ground_truth_sac_passes_the_check(swil_check_arms):
  """The positive control: SAC on the env reward, same seeds, SAC settings and budget as
  SWIL's check, passes the bar that SWIL must pass."""
  norm = swil_check_arms["sac"]
  assert norm.mean() >= SWIL_CHECK, norm


@pytest.mark.parametrize("arm", ["zeroed", "flipped"])
def test_swil_potential_reward_zeroed_or_flipped_stays_below_the_control_bar(swil_check_arms,
                                                                             arm):
  norm = swil_check_arms[arm]
  assert norm.mean() <= CONTROL_CHECK, norm

"""End-to-end trainer tests on tiny configs (inverted_pendulum, positional backend)."""
import dataclasses
import json
import subprocess
import sys
from typing import NamedTuple

import jax
import numpy as np
import pytest

from swil_jax import train
from swil_jax import config as config_lib
from swil_jax.config import DiscConfig, EnvConfig, RewardConfig, SACConfig, TrainConfig
from conftest import GOAL_ENV


def tiny(demos: str | None = None, **kw) -> TrainConfig:
  base = TrainConfig(
      env=EnvConfig(name="inverted_pendulum", backend="positional", episode_length=200),
      algo="swil" if demos else "sac", demos=demos, num_demos=4, num_envs=4,
      total_steps=1256, learning_starts=256, log_every=500, eval_every=500,
      checkpoint_every=500, eval_episodes=4, buffer_size=10_000,
      # The max-sw preset's SWIL and SAC settings (presets.PRESETS["max-sw"]: max-SW loss,
      # 10 unbounded slices, nearest rule, relabelled per batch, standardized, alpha lr
      # 3e-4, no policy delay): the measured returns below were taken with these.
      sac=SACConfig(batch_size=64, alpha_lr=3e-4, policy_delay=1),
      disc=DiscConfig(batch_size=64, loss="max_sw", expert_label=1, bounded=False,
                      num_slices=10),
      reward=RewardConfig(num_atoms=64, rule="nearest", relabel=True, standardize=True))
  return dataclasses.replace(base, **kw)


def strip_time(lines):
  """Metrics lines without their wall-clock measurements (runlog.TIMING_KEYS)."""
  from swil_jax.runlog import TIMING_KEYS
  return [{k: v for k, v in m.items() if k not in TIMING_KEYS} for m in lines]


# The vmapped-seeds check (seed j of a sweep is seed j run alone, float64) is part of
# tests/test_arms.py's 2-arm x 2-seed program.


@pytest.mark.slow  # SAC learning from the env reward is in the default suite as
# tests/test_learning_check.py::test_ground_truth_sac_passes_the_check (point_goal, 2 seeds)
def test_sac_with_ground_truth_reward_raises_return():
  r = train.train(tiny(None, total_steps=2756), seeds=1)
  first, last = r.metrics[0]["eval_return_mean"], r.metrics[-1]["eval_return_mean"]
  # Measured: ~60 after the first 500 steps, 200/200 (the episode cap) by 2.7k steps.
  assert last >= 150 and last > first + 50, (first, last)


@pytest.mark.slow  # passes with the reward zeroed too: SWIL's learning claim and
# its failing controls are tests/test_learning_check.py (point_goal); kept as an end-to-end run
def test_swil_from_scripted_demos_raises_return_toward_demos(pendulum_demos):
  r = train.train(tiny(pendulum_demos, total_steps=2756), seeds=1)
  demo_return = 200.0  # the scripted expert balances all 200 steps (conftest)
  first, last = r.metrics[0]["eval_return_mean"], r.metrics[-1]["eval_return_mean"]
  assert last >= 0.6 * demo_return and last > first + 40, (first, last)
  np.testing.assert_allclose(r.normalized_return, r.eval_returns.mean(1) / demo_return, rtol=1e-6)
  # The SWIL reward is really used: relabelled rewards are not the env's constant 1.
  assert all(m["reward_std"] > 0 for m in r.metrics)


@pytest.mark.slow  # CI runs the SIGKILL + --resume version in tests/test_reliability.py
def test_resumed_run_reproduces_uninterrupted_run(pendulum_demos, tmp_path):
  cfg = tiny(pendulum_demos, total_steps=1756)
  full = train.train(cfg, seeds=1, out_dir=str(tmp_path / "full"))
  part = tmp_path / "part"
  train.train(cfg, seeds=1, out_dir=str(part), stop_after_chunks=2)
  assert len((part / "metrics.jsonl").read_text().splitlines()) == 2
  resumed = train.train(cfg, seeds=1, out_dir=str(part), resume=True)
  assert strip_time(resumed.metrics) == strip_time(full.metrics)
  lines = [json.loads(x) for x in (part / "metrics.jsonl").read_text().splitlines()]
  assert [m["env_steps"] for m in lines] == [m["env_steps"] for m in full.metrics]
  jax.tree.map(np.testing.assert_array_equal, jax.device_get(full.policy_params),
               jax.device_get(resumed.policy_params))


# The CLI subprocesses' whole environment: JAX_LOG_COMPILES=1 logs a "Compiling ..." line to
# stderr for every XLA compilation (an event, not a clock).
CLI_ENV = {"JAX_PLATFORMS": "cpu", "PATH": "", "JAX_LOG_COMPILES": "1"}


BAD_ARGS = [
    (["--env", "pong"], "unknown env 'pong'"),
    (["--env", "hopper", "--backend", "warp9"], "unknown backend 'warp9'"),
    (["--algo", "gail2"], "unknown algo 'gail2'"),
    (["--num_envs", "0"], "num_envs must be a positive integer"),
    (["--sac.tau", "abc"], "config key 'sac.tau': cannot read 'abc' as float"),
    (["--total_steps", "1.5"], "config key 'total_steps': cannot read '1.5' as int"),
    (["--preset", "gpu9"], "unknown preset 'gpu9'"),
    (["--sac.batch_size", "512", "--buffer_size", "300"], "larger than buffer_size"),
    (["--reward.space", "xyz"], "unknown reward.space 'xyz'"),
    # the learners' and baselines' own sections, checked by validation.validate too (one
    # line, exit 2, before the env is built)
    (["--algo", "gail-ppo", "--ppo.clip_eps", "-1"], "ppo.clip_eps must be a positive number"),
    (["--algo", "bc", "--bc.num_steps", "0"], "bc.num_steps must be a positive integer"),
    (["--algo", "dac", "--baselines.pwil_beta", "0"], "baselines.pwil_beta must be a positive"),
    (["--seeds", "2", "--cpu-devices", "3"], "--cpu-devices 3 must be >= 1 and divide the runs"),
    (["--preset", "hopper"], "--preset 'hopper' is an env, not a preset: choose it with --env"),
]

# The CLI's main() on each argument list, in ONE Python (one import of jax and brax instead
# of one per case: ~5 s each), with a marker line on stderr before each case. JAX's
# "Compiling ..." log lines go to the same stderr, in order, so each case's segment holds
# its own messages and compilations. A case that compiled something would show it in its
# own segment; a later case could only miss a compilation that an earlier case made and
# showed, so all segments clean means no case compiled anything.
_CLI_CASES = """
import json, sys
from swil_jax import cli
for i, args in enumerate(json.loads(sys.argv[1])):
  print(f"@@ case {i}", file=sys.stderr, flush=True)
  try:
    code = cli.main(args)
  except SystemExit as e:
    code = e.code
  sys.stderr.flush()
  print(f"@@ exit {i} {code}", file=sys.stderr, flush=True)
print("@@ control", file=sys.stderr, flush=True)
import jax.numpy as jnp
print(jnp.ones(3) + 1)
"""


def _existing_run_args(run_dir) -> list[str]:
  return ["--env", "inverted_pendulum", "--backend", "positional", "--algo", "sac",
          "--out", str(run_dir)]


@pytest.fixture(scope="module")
def bad_cli_runs(tmp_path_factory) -> dict:
  """{"runs": [(exit code, stderr segment)] of BAD_ARGS in order, "existing": (exit code,
  stderr segment, run dir) of a run into a directory that holds a metrics.jsonl (the last
  case, so that it cannot hide another case's compilation), "control": the stderr after
  them, of one compilation} (see _CLI_CASES)."""
  existing = tmp_path_factory.mktemp("existing_run")
  (existing / "metrics.jsonl").write_text("{}\n")
  cases = [a for a, _ in BAD_ARGS] + [_existing_run_args(existing)]
  p = subprocess.run([sys.executable, "-c", _CLI_CASES, json.dumps(cases)],
                     capture_output=True, text=True, timeout=600,
                     env=CLI_ENV)
  assert p.returncode == 0, p.stderr[-3000:]
  runs = []
  for i in range(len(cases)):
    seg = p.stderr.split(f"@@ case {i}\n", 1)[1].split(f"@@ exit {i} ", 1)
    runs.append((int(seg[1].split("\n", 1)[0]), seg[0]))
  assert p.stdout.strip() == "[2. 2. 2.]", p.stdout
  return {"runs": runs[:len(BAD_ARGS)], "existing": (*runs[-1], existing),
          "control": p.stderr.split("@@ control\n", 1)[1]}


@pytest.mark.parametrize("case", range(len(BAD_ARGS)),
                         ids=[f"{' '.join(a)} -> {m}" for a, m in BAD_ARGS])
def test_cli_rejects_bad_values_before_compiling(bad_cli_runs, case):
  rc, err = bad_cli_runs["runs"][case]
  assert rc == 2 and BAD_ARGS[case][1] in err, err
  assert "Compiling " not in err, err   # import + validation only; nothing is built or compiled


def test_compile_log_that_the_cli_checks_above_read_is_visible(bad_cli_runs):
  """Positive control for `not compiled`: after the CLI's own setup (main() on the bad
  inputs above, whatever it filters), a compilation in the same process still prints its
  "Compiling ..." line."""
  assert "num_envs must be a positive integer" in bad_cli_runs["runs"][3][1]
  assert "Compiling " in bad_cli_runs["control"], bad_cli_runs["control"]


def test_cli_refuses_existing_run_dir(bad_cli_runs):
  """main() on a --out that holds a run (bad_cli_runs' last case, in the same Python)."""
  rc, err, run_dir = bad_cli_runs["existing"]
  assert rc == 2 and "already exists" in err and "--resume" in err, err
  assert (run_dir / "metrics.jsonl").read_text() == "{}\n"  # untouched


def test_config_rejects_unknown_keys():
  with pytest.raises(config_lib.ConfigError, match="unknown config key 'sac.gamma'"):
    config_lib.config_from_dict({"sac": {"gamma": 0.9}})


def test_checkpoint_every_zero_writes_no_checkpoint_and_the_same_run(tmp_path):
  """checkpoint_every=0 (table1's default: a 5-seed humanoid replay is ~10 GB) saves
  nothing, not even the final step, and trains exactly the same run (on point_goal, whose
  programs compile in seconds) with 16 x 16 nets (what is checked does not depend on the
  widths; tiny's 256 x 256 nets made the two trainings' run time most of this test's)."""
  cfg = tiny(total_steps=756, env=GOAL_ENV,
             sac=dataclasses.replace(tiny().sac, policy_hidden=(16, 16), q_hidden=(16, 16)))
  off = train.train(dataclasses.replace(cfg, checkpoint_every=0), out_dir=str(tmp_path / "off"))
  on = train.train(cfg, out_dir=str(tmp_path / "on"))
  assert on.schedule.checkpoint_every_chunks >= 1 and off.schedule.checkpoint_every_chunks == 0
  assert sorted(p.name for p in (tmp_path / "on" / "checkpoints").iterdir() if p.name.isdigit())
  off_ckpt = tmp_path / "off" / "checkpoints"
  assert not off_ckpt.exists() or not [p for p in off_ckpt.iterdir() if p.name.isdigit()]
  assert (tmp_path / "off" / "summary.json").exists()
  assert strip_time(off.metrics) == strip_time(on.metrics)
  with pytest.raises(config_lib.ConfigError, match="checkpoint_every must be a non-negative"):
    train.train(dataclasses.replace(cfg, checkpoint_every=-1))


class _AbstractState(NamedTuple):
  replay: object


class _FakeDevice:
  device_kind = "fake accelerator"

  def __init__(self, limit):
    self.limit = limit

  def memory_stats(self):
    return {"bytes_limit": self.limit}


class _HostDevice:
  """A CPU device with 50 kB of host memory available (train.device_memory_bytes reads
  /proc/meminfo for devices without memory stats: patched below)."""
  device_kind = "cpu"

  def memory_stats(self):
    return None


@pytest.fixture
def small_host(monkeypatch):
  real = train.device_memory_bytes
  monkeypatch.setattr(train, "device_memory_bytes",
                      lambda d: (50_000, "the host's available memory")
                      if isinstance(d, _HostDevice) else real(d))


def test_memory_check_names_bytes_device_and_flag(goal_demos, small_host):
  """check_memory sums the abstract state's bytes per device and refuses one that does
  not fit, naming the bytes, the device's memory and the flag."""
  cfg = tiny(goal_demos, env=GOAL_ENV, buffer_size=1000)
  # a replay of 1000 transitions of point_goal (obs 1, action 1): 2 obs + action + reward,
  # termination, truncation = 6 float32 = 24 bytes each
  state = jax.ShapeDtypeStruct((3, 1000, 1), np.float32)
  from swil_jax import replay as replay_lib
  from swil_jax.types import Transition
  data = Transition(*(jax.ShapeDtypeStruct((3, 1000) + s, np.float32)
                      for s in ((1,), (1,), (), (1,), (), ())))
  abstract = _AbstractState(replay=replay_lib.ReplayState(
      data=data, position=jax.ShapeDtypeStruct((3,), np.int32),
      size=jax.ShapeDtypeStruct((3,), np.int32)))
  del state
  assert train.check_memory(cfg, abstract, runs=3, num_devices=1,
                            device=_FakeDevice(10**6)) == 3 * 1000 * 24 + 24
  assert train.check_memory(cfg, abstract, runs=3, num_devices=3,
                            device=_FakeDevice(10**6)) == 1000 * 24 + 8
  with pytest.raises(config_lib.ConfigError) as e:
    train.check_memory(cfg, abstract, runs=3, num_devices=1, device=_FakeDevice(50_000))
  assert str(e.value) == (
      "the train state needs 72.0 kB per device, of which the replay buffers 72.0 kB "
      "(buffer_size 1000 x 24 bytes per transition x 3 runs), more than the 50.0 kB of fake "
      "accelerator memory; lower --buffer_size (or --seeds / the arms)")
  have, what = train.device_memory_bytes(jax.devices("cpu")[0])   # the host's, on a CPU
  assert have > 10**8 and "host" in what
  # Host devices share the host's memory: 3 of them need the whole 72 kB in it.
  with pytest.raises(config_lib.ConfigError) as e:
    train.check_memory(cfg, abstract, runs=3, num_devices=3, device=_HostDevice())
  assert str(e.value).startswith(
      "the train state needs 72.0 kB on the 3 host devices together, of which the replay "
      "buffers 72.0 kB")
  assert str(e.value).endswith("more than the 50.0 kB of the host's available memory; "
                               "lower --buffer_size (or --seeds / the arms)")


def test_oversized_buffer_is_refused_before_compiling(goal_demos, tmp_path):
  """A replay that cannot fit in this machine's memory: ConfigError naming the bytes, the
  memory and --buffer_size, before anything is compiled or written to --out."""
  cfg = tiny(goal_demos, env=GOAL_ENV, buffer_size=2 * 10**9)
  out = tmp_path / "run"
  with jax.log_compiles(True):
    import logging
    records = []
    handler = logging.Handler()
    handler.emit = records.append
    logging.getLogger("jax").addHandler(handler)
    try:
      with pytest.raises(config_lib.ConfigError, match=r"replay buffers 48\.00 GB \(buffer_size "
                         r"2000000000 x 24 bytes per transition x 1 runs\).*lower --buffer_size"):
        train.train(cfg, out_dir=str(out))
    finally:
      logging.getLogger("jax").removeHandler(handler)
  assert not [r for r in records if "Finished XLA compilation" in r.getMessage()
              and "init" in r.getMessage()]
  assert not (out / "config.json").exists()
  with pytest.raises(config_lib.ConfigError, match="at most 2\\*\\*31 - 1: replay slots are int32"):
    train.validate(tiny(goal_demos, env=GOAL_ENV, buffer_size=2**31))


@pytest.mark.parametrize("algo", ["gail-ppo", "bc"])
def test_prefill_actions_refused_by_a_learner_without_replay(goal_demos, algo):
  """PPO and BC have no replay prefill: a non-default prefill_actions is refused by name
  before anything is built; the default passes the same check (the off-policy learner
  takes either value)."""
  cfg = tiny(goal_demos, env=GOAL_ENV, algo=algo)
  train.validate(cfg)
  with pytest.raises(config_lib.ConfigError,
                     match=rf"prefill_actions \('policy'\).*algo '{algo}'.*no replay buffer"):
    train.validate(dataclasses.replace(cfg, prefill_actions="policy"))
  train.validate(tiny(goal_demos, env=GOAL_ENV, prefill_actions="policy"))

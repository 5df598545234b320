"""swil_jax/cpu_devices.py: how many host devices, and the XLA flags that make them."""
import json
import os
import shutil
import subprocess
import sys

import numpy as np
import pytest

from swil_jax import cpu_devices


@pytest.mark.parametrize("runs, cores, expected", [
    (8, 2, 2), (6, 2, 2), (3, 2, 1), (1, 16, 1), (6, 4, 3), (12, 16, 12), (7, 7, 7),
    (10, 4, 2), (2, 1, 1)])
def test_devices_for_is_the_largest_count_up_to_the_cores_that_divides_the_runs(
    runs, cores, expected):
  assert cpu_devices.devices_for(runs, cores) == expected


def test_devices_for_rejects_zero():
  with pytest.raises(ValueError, match="runs=0"):
    cpu_devices.devices_for(0, 2)


def _devices_after(code: str, xla_flags: str) -> list[str]:
  """Runs `code` (which ends by printing) in a fresh Python with XLA_FLAGS set."""
  env = dict(os.environ, XLA_FLAGS=xla_flags, JAX_PLATFORMS="cpu")
  out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True,
                       check=True)
  return out.stdout.split()


SPLIT = ("from swil_jax import cpu_devices; import os, jax; ok = cpu_devices.split_cores(2); "
         "print(ok, jax.device_count(), os.environ['XLA_FLAGS'].replace(' ', ','))")


def test_split_cores_makes_that_many_devices_before_the_backend_starts():
  ok, count, flags = _devices_after(SPLIT, "--xla_backend_optimization_level=0")
  assert (ok, count) == ("True", "2")
  # the caller's flags are kept, the two are added
  assert flags.split(",") == ["--xla_backend_optimization_level=0",
                              "--xla_force_host_platform_device_count=2",
                              "--xla_cpu_multi_thread_eigen=false"]


def test_split_cores_leaves_a_device_count_the_caller_set():
  ok, count, _ = _devices_after(SPLIT, "--xla_force_host_platform_device_count=3")
  assert (ok, count) == ("False", "3")


def test_split_cores_after_the_backend_started_changes_nothing():
  code = ("from swil_jax import cpu_devices; import os, jax; jax.devices(); "
          "ok = cpu_devices.split_cores(2); print(ok, jax.device_count(), "
          "'--xla_force_host_platform_device_count' in os.environ.get('XLA_FLAGS', ''))")
  assert _devices_after(code, "") == ["False", "1", "False"]


# A tiny `--preset probe` CLI run (2 seeds, 300 env steps) with 16x16 actor, critics and
# projection net: what is checked here does not depend on the widths, and at the preset's
# 256x256 running the updates takes much of a run's time.
PROBE_RUN = ("--preset", "probe", "--seeds", "2", "--total_steps", "300", "--eval_every", "300",
             "--log_every", "300", "--checkpoint_every", "0", "--no-progress",
             "--sac.policy_hidden", "16,16", "--sac.q_hidden", "16,16", "--disc.hidden", "16,16")


def _cli_run(out, *extra: str) -> tuple[list[float], dict, dict]:
  """(per-seed eval returns, the last metrics line, summary.json) of a PROBE_RUN into `out`
  (its own process: --cpu-devices splits the devices before jax starts)."""
  p = subprocess.run([sys.executable, "-m", "swil_jax.train", *PROBE_RUN, "--out", str(out),
                      *extra], capture_output=True, text=True, timeout=600,
                     env=dict(os.environ, JAX_PLATFORMS="cpu"))
  assert p.returncode == 0, p.stderr[-3000:]
  returns = json.loads(p.stdout.strip().splitlines()[-1])["eval_return_mean_per_seed"]
  lines = (out / "metrics.jsonl").read_text().splitlines()
  return returns, json.loads(lines[-1]), json.loads((out / "summary.json").read_text())


@pytest.fixture(scope="module")
def two_device_run(tmp_path_factory):
  """(run directory, _cli_run's figures) of a `--cpu-devices 2` PROBE_RUN, shared by the two
  tests that need one."""
  out = tmp_path_factory.mktemp("cpu_devices") / "run_cpu_devices_2"
  return out, _cli_run(out, "--cpu-devices", "2")


# Per-seed training metrics, each a mean over the chunk's updates: smooth in the parameters,
# so rounding moves them little.
SMOOTH = ("q_loss_per_seed", "policy_loss_per_seed", "alpha_per_seed", "entropy_per_seed",
          "reward_mean_per_seed")


def test_cli_cpu_devices_2_gives_the_one_device_results_to_rounding(two_device_run, tmp_path):
  one, m_one, s_one = _cli_run(tmp_path / "run")
  two, m_two, s_two = two_device_run[1]
  assert len(two) == 2
  # The two seeds' train state was spread over the 2 host devices (one seed each), and the
  # run without the flag kept it on one.
  assert (s_one["state_devices"], s_two["state_devices"]) == (1, 2)
  # The same seeds' computation on two single-threaded devices: other float rounding only.
  # The training metrics after these ~44 SAC updates agree to <= 1.3e-6 relative (measured
  # at 16x16; 6e-5 at 256x256); a seed that ran with another seed's keys or data would
  # differ by far more.
  for k in SMOOTH:
    np.testing.assert_allclose(m_two[k], m_one[k], rtol=1e-3, atol=1e-6, err_msg=k)
  # The eval return of a deterministic policy amplifies rounding (a trajectory that splits
  # off by one step changes the sum): measured 1.6e-7 relative at 16x16, 5e-5 to 2e-3 at
  # 256x256. The seeds' returns differ by a factor ~3.5 from each other, so 2% still tells
  # a mixed-up seed apart.
  np.testing.assert_allclose(two, one, rtol=2e-2)


def _main(capsys, *argv):
  """The in-process CLI, train() refused: (exit code, stderr)."""
  from swil_jax import cli
  try:
    code = cli.main([str(a) for a in argv])
  except SystemExit as e:
    code = e.code
  return code, capsys.readouterr().err


def test_cpu_devices_is_recorded_and_a_resume_on_another_count_is_refused(
    two_device_run, tmp_path, monkeypatch, capsys):
  """A `--cpu-devices 2` run (its own process: the devices are split before jax starts)
  records 2 in config.json. A resume with another count, or with one where the run had
  none, is refused before anything is built; a resume without the flag takes the stored 2
  (here refused by cpu_devices.use: this process has started jax on 1 device); train()
  itself refuses a resume with another cpu_devices."""
  import jax

  from swil_jax import config, train
  jax.devices()   # this process's backend has started: cpu_devices.use cannot split it now
  out = tmp_path / "run"
  shutil.copytree(two_device_run[0], out)   # a copy: its config.json is rewritten below
  stored = json.loads((out / "config.json").read_text())
  assert stored["cpu_devices"] == 2

  def never(*args, **kwargs):
    raise AssertionError("train() was called")
  monkeypatch.setattr(train, "train", never)
  code, err = _main(capsys, "--out", out, "--resume", "--cpu-devices", "1")
  assert code == 2 and (f"--resume: {out} was started with --cpu-devices 2; resume it with "
                        "--cpu-devices 2 or without the flag") in err, err
  code, err = _main(capsys, "--out", out, "--resume")
  assert code == 2 and "--cpu-devices 2: this process already has 1 device(s)" in err, err
  (out / "config.json").write_text(json.dumps(dict(stored, cpu_devices=None)))
  code, err = _main(capsys, "--out", out, "--resume", "--cpu-devices", "2")
  assert code == 2 and (f"--resume: {out} was started without --cpu-devices (one device on "
                        "all cores); drop --cpu-devices 2") in err, err
  monkeypatch.undo()
  (out / "config.json").write_text(json.dumps(stored))
  with pytest.raises(config.ConfigError, match="cpu_devices: stored 2, given None"):
    train.train(config.config_from_dict(stored["config"]), seeds=2, out_dir=str(out),
                resume=True)

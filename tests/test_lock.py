"""The run-directory lock (swil_jax/runlock.py).

Part 1 locks directories from this process and from tiny `python -c` holders (no JAX, ~1 s).
Part 2 runs the real CLI on the tiny point_goal config of test_reliability.py (its
`cli` fixture: a persistent compilation cache, XLA's lowest optimization level): a trainer
held at a gate (stdin) right before its first compiled chunk keeps the lock while a second
trainer is refused; a SIGKILLed trainer's stale lock does not block `--resume`.
"""
import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest

from swil_jax import runlock
from swil_jax import config as config_lib
from swil_jax.runlock import LOCK_FILE, RunDirLocked, RunLock
from test_reliability import CHUNK_STEPS, PREFILL, tiny_config, cli  # noqa: F401 (fixture)

# ============================================================================ part 1: the lock

# Holds the lock on argv[1], says so on stdout, then waits for stdin (or a kill).
_HOLDER = """
import sys
from swil_jax.runlock import RunLock
lock = RunLock()
lock.acquire(sys.argv[1], resume=len(sys.argv) > 2)
print("locked", flush=True)
sys.stdin.readline()
lock.release()
"""


def _hold(d: Path, *, resume: bool = False) -> subprocess.Popen:
  p = subprocess.Popen([sys.executable, "-c", _HOLDER, str(d)] + (["resume"] if resume else []),
                       stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                       text=True)
  line = p.stdout.readline()
  assert line == "locked\n", (line, p.stderr.read())
  return p


def _snapshot(d: Path) -> dict:
  return {p: (p.read_bytes(), p.stat().st_mtime_ns) for p in sorted(d.rglob("*")) if p.is_file()}


def test_a_second_lock_in_this_process_is_refused_and_release_leaves_nothing(tmp_path):
  d = tmp_path / "a" / "run"
  with RunLock() as lock:
    lock.acquire(d)
    assert lock.held and (d / LOCK_FILE).read_text().split()[0] == str(os.getpid())
    with pytest.raises(RunDirLocked, match=rf"run directory {d} is in use by this process "
                                           rf"\(pid {os.getpid()}: a train\(\) call"):
      RunLock().acquire(d)
  assert not d.exists()   # created by the lock, nothing else written: removed again
  d.mkdir()
  (d / "config.json").write_text("{}")
  with RunLock() as lock:
    lock.acquire(d, resume=True)
  assert sorted(os.listdir(d)) == ["config.json"]   # the lock file goes, the run stays
  # Nothing to lock: the caller's own checks refuse these.
  with RunLock() as lock:
    lock.acquire(tmp_path / "missing", resume=True)
    (tmp_path / "file").write_text("x")
    lock.acquire(tmp_path / "file")
    assert not lock.held and not (tmp_path / "missing").exists()


def test_another_process_holding_the_lock_is_named_and_a_killed_ones_lock_is_stale(tmp_path):
  d = tmp_path / "run"
  d.mkdir()
  (d / "config.json").write_text("{}")
  holder = _hold(d, resume=True)
  before = _snapshot(d)
  with pytest.raises(RunDirLocked) as e:
    RunLock().acquire(d, resume=True)
  assert str(e.value) == (f"run directory {d} is in use by another trainer, pid {holder.pid}; "
                          "wait for it to end or stop it (then continue with --resume), or "
                          "choose another --out (nothing was touched)")
  assert e.value.pid == holder.pid and isinstance(e.value, FileExistsError)
  assert _snapshot(d) == before
  holder.kill()
  holder.wait()
  assert (d / LOCK_FILE).read_text().split()[0] == str(holder.pid)   # stale, left behind
  with RunLock() as lock:
    lock.acquire(d, resume=True)   # the kernel dropped the dead process's flock
    assert (d / LOCK_FILE).read_text().split()[0] == str(os.getpid())
  # A holder that ends normally removes its lock file.
  holder = _hold(d, resume=True)
  holder.communicate("\n", timeout=60)
  assert holder.returncode == 0 and sorted(os.listdir(d)) == ["config.json"]


def test_a_lock_file_removed_under_a_waiting_opener_is_not_trusted(tmp_path, monkeypatch):
  """A releaser unlinks the file between our open and our flock: we must lock the new one."""
  d = tmp_path / "run"
  first = RunLock()
  first.acquire(d)
  real_flock, calls = runlock.fcntl.flock, []

  def flock(fd, op):
    calls.append(fd)
    if len(calls) == 1:   # our open saw the held file; now its holder releases
      first.release()
    return real_flock(fd, op)

  monkeypatch.setattr(runlock.fcntl, "flock", flock)
  with RunLock() as lock:
    lock.acquire(d)
    assert len(calls) == 2   # locked the orphaned file, saw it was not at the path, retried
    st, fst = os.stat(d / LOCK_FILE), os.fstat(lock._fd)
    assert (st.st_dev, st.st_ino) == (fst.st_dev, fst.st_ino)
    with pytest.raises(RunDirLocked):
      RunLock().acquire(d)


# ============================================================================ part 2: the CLI

NUM_CHUNKS = 2

# The CLI, stopped before its compiled chunk number GATE_AT (1-based) is called: it says
# "at gate" on stdout and waits for a line on stdin. By then it holds the lock and has
# written config.json (and the checkpoints of the chunks before).
_GATED = """
import os, sys
import jax.stages
from swil_jax import cli
call, n, gate = jax.stages.Compiled.__call__, [0], int(os.environ["GATE_AT"])
def gated(self, *args, **kwargs):
  n[0] += 1
  if n[0] == gate:
    print("at gate", flush=True)
    sys.stdin.readline()
  return call(self, *args, **kwargs)
jax.stages.Compiled.__call__ = gated
sys.exit(cli.main(sys.argv[1:]))
"""


@pytest.fixture(scope="module")
def short_config(goal_demos, tmp_path_factory) -> Path:
  f = tmp_path_factory.mktemp("lock_cfg") / "short.json"
  f.write_text(json.dumps(dict(tiny_config(goal_demos),
                               total_steps=PREFILL + NUM_CHUNKS * CHUNK_STEPS)))
  return f


def _gated(cli, gate_at: int, *args) -> subprocess.Popen:
  p = subprocess.Popen([sys.executable, "-c", _GATED, "--no-progress"] + [str(a) for a in args],
                       stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                       text=True, env=dict(cli.env, GATE_AT=str(gate_at)))
  for line in p.stdout:
    if line == "at gate\n":
      return p
  raise AssertionError(f"the trainer ended before its gate: {p.stderr.read()[-3000:]}")


def test_a_second_trainer_on_a_live_run_dir_is_refused_and_the_first_finishes(
    cli, short_config, tmp_path, capsys):
  """The second trainer is this process (`cli.main`): it is refused at the lock, before
  any env is built or program compiled, so a fresh process would only add its imports."""
  from swil_jax import cli as cli_mod
  run = tmp_path / "run"
  first = _gated(cli, 1, "--config", short_config, "--out", run)
  try:
    assert (run / LOCK_FILE).read_text().split()[0] == str(first.pid)
    before = _snapshot(run)
    for args in (["--config", short_config, "--out", run], ["--resume", "--out", run]):
      capsys.readouterr()
      with pytest.raises(SystemExit) as e:
        cli_mod.main(["--no-progress"] + [str(a) for a in args])
      rc, err = e.value.code, capsys.readouterr().err
      assert rc == 2 and err.splitlines()[-1] == (
          f"error: run directory {run} is in use by another trainer, pid {first.pid}; wait "
          "for it to end or stop it (then continue with --resume), or choose another --out "
          "(nothing was touched)"), err[-3000:]
      assert "Traceback" not in err and _snapshot(run) == before
  finally:
    out, err = first.communicate("\n", timeout=300)
  assert first.returncode == 0, err[-3000:]
  assert [json.loads(x)["chunk"] for x in (run / "metrics.jsonl").read_text().splitlines()] == [
      1, 2]
  assert (run / "summary.json").exists() and not (run / LOCK_FILE).exists()


@pytest.mark.slow  # in-process: test_another_process_holding_the_lock_..._is_stale (CI time)
def test_a_sigkilled_runs_stale_lock_does_not_block_resume(cli, short_config, tmp_path):
  run = tmp_path / "run"
  p = _gated(cli, 2, "--config", short_config, "--out", run)   # chunk 1 done
  p.send_signal(signal.SIGKILL)
  p.wait()
  assert p.returncode == -signal.SIGKILL
  assert (run / LOCK_FILE).read_text().split()[0] == str(p.pid)   # stale: its holder is gone
  rc, _, err = cli.run("--resume", "--out", run)
  assert rc == 0, err[-3000:]
  assert [json.loads(x)["chunk"] for x in (run / "metrics.jsonl").read_text().splitlines()] == [
      1, 2]
  assert (run / "summary.json").exists() and not (run / LOCK_FILE).exists()


def test_programmatic_train_on_a_locked_dir_raises_before_the_env_is_built(
    short_config, tmp_path, monkeypatch):
  from swil_jax import train

  def boom(*a, **k):
    raise AssertionError("the env was built before the lock was checked")

  monkeypatch.setattr(train.rollout, "make_env", boom)
  cfg = config_lib.config_from_dict(json.loads(short_config.read_text()))
  run = tmp_path / "run"
  holder = _hold(run)
  try:
    with pytest.raises(RunDirLocked, match=rf"run directory {run} is in use by another trainer, "
                                           rf"pid {holder.pid};"):
      train.train(cfg, out_dir=str(run))
    assert os.listdir(run) == [LOCK_FILE]
  finally:
    holder.communicate("\n", timeout=60)
  assert not run.exists()   # the holder created it and wrote nothing else

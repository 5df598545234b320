"""Reliability: checkpoints, exact resume after SIGKILL, divergence, input validation.

Part 1 tests `swil_jax.checkpoint` alone on small pytrees (seconds). Part 2 runs the real
CLI on a tiny point_goal SWIL config, in subprocesses where a run is killed or signalled
(and for the reference run) and through `cli.main` in this process for the resumes that
need no fresh process; those share one persistent
JAX compilation cache (module fixture) and use XLA's lowest CPU optimization level, which
cuts the first compile from ~65 s to ~20 s on this machine. Every run of a comparison
uses the same flags, so "bitwise equal" still compares two runs of one program.
"""
import glob
import json
import os
import random
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from conftest import run_cli
from swil_jax import checkpoint as ckpt_lib
from swil_jax import runlog

# ============================================================================ part 1: Checkpointer


def _state(offset: float = 0.0) -> dict:
  """A small pytree with every leaf kind of a TrainState: f32, i32, bool, 0-d, PRNG keys."""
  return {
      "params": {"w": jnp.arange(1000, dtype=jnp.float32) + offset,
                 "b": jnp.full((3, 4), 0.5 + offset, jnp.float32)},
      "count": jnp.asarray(7, jnp.int32),
      "done": jnp.asarray([True, False, True]),
      "key": jax.random.split(jax.random.key(3), 2),   # a batch of typed keys
  }


def _assert_same(a, b):
  la, lb = jax.tree.leaves(a), jax.tree.leaves(b)
  assert len(la) == len(lb)
  for x, y in zip(la, lb):
    assert x.dtype == y.dtype and x.shape == y.shape
    if ckpt_lib.is_key(x):
      x, y = jax.random.key_data(x), jax.random.key_data(y)
    np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


def _files(step_dir: Path) -> list[Path]:
  return sorted(p for p in step_dir.rglob("*") if p.is_file())


def test_checkpoint_round_trip_is_exact_for_concrete_and_abstract_templates(tmp_path):
  c = ckpt_lib.Checkpointer(str(tmp_path / "ck"), keep=2)
  c.save(1, _state(), {"chunk": 1, "env_steps": 100})
  step, state, meta = c.restore_latest(_state(9.0))  # template values are irrelevant
  assert step == 1 and meta == {"chunk": 1, "env_steps": 100}
  _assert_same(state, _state())
  # A template from jax.eval_shape (no arrays at all) restores the same thing.
  _, state2, _ = c.restore_latest(jax.eval_shape(_state))
  _assert_same(state2, _state())
  assert str(state2["key"].dtype) == str(_state()["key"].dtype)


def _state_with_empty_leaves(offset: float = 0.0) -> dict:
  """_state plus zero-size leaves, as an MJX pipeline state holds (`act`, `sensordata`,
  `mocap_pos` of a model without actuator state, sensors or mocap bodies: [runs, envs, 0])."""
  return dict(_state(offset), act=jnp.zeros((1, 4, 0), jnp.float32),
              mocap=jnp.zeros((1, 4, 0, 3), jnp.float32), ids=jnp.zeros((0,), jnp.int32),
              no_keys=jax.random.split(jax.random.key(1), 0))


def test_zero_size_leaves_round_trip_and_a_changed_one_is_refused(tmp_path):
  """Orbax refuses to save zero-size arrays ("Cannot save arrays with zero size"): they are
  listed in the meta JSON and rebuilt from the template, concrete or abstract."""
  c = ckpt_lib.Checkpointer(str(tmp_path / "ck"), keep=2)
  c.save(1, _state_with_empty_leaves(), {"chunk": 1})
  _, state, meta = c.restore_latest(_state_with_empty_leaves(9.0))
  assert meta == {"chunk": 1}
  _assert_same(state, _state_with_empty_leaves())
  _, state2, _ = c.restore_latest(jax.eval_shape(_state_with_empty_leaves))
  _assert_same(state2, _state_with_empty_leaves())
  assert str(state2["no_keys"].dtype) == str(_state()["key"].dtype)
  # A template whose zero-size leaf has another shape, or has data there, is another state.
  for other, expected in [
      (dict(_state_with_empty_leaves(), act=jnp.zeros((1, 5, 0), jnp.float32)),
       r"float32\[1, 5, 0\]"),
      (dict(_state_with_empty_leaves(), ids=jnp.zeros((2,), jnp.int32)),
       r"expected int32\[2\]"),
      (dict(_state(), act=jnp.zeros((1, 4, 0), jnp.float32)), "checkpoint has 9 arrays, "
       "the train state has 6")]:
    with pytest.raises(ckpt_lib.CheckpointError, match=expected):
      c.restore_latest(other)
  assert c.steps() == [1]


def test_checkpointer_keeps_the_last_k(tmp_path):
  c = ckpt_lib.Checkpointer(str(tmp_path / "ck"), keep=2)
  for s in range(1, 6):
    c.save(s, _state(float(s)), {"chunk": s})
  assert c.steps() == [4, 5]
  assert sorted(os.listdir(tmp_path / "ck")) == ["4", "5"]
  assert c.restore_latest(_state())[2] == {"chunk": 5}
  with pytest.raises(ValueError, match="keep must be a positive integer"):
    ckpt_lib.Checkpointer(str(tmp_path / "ck2"), keep=0)


def test_restore_rejects_a_template_of_another_structure(tmp_path):
  c = ckpt_lib.Checkpointer(str(tmp_path / "ck"))
  c.save(1, _state(), {})
  other = dict(_state(), params={"w": jnp.zeros(999, jnp.float32), "b": jnp.zeros((3, 4))})
  with pytest.raises(ckpt_lib.CheckpointError, match=r"(?s)none of the 1 checkpoints .*"
                     r"expected float32\[999\]"):
    c.restore_latest(other)
  assert c.steps() == [1]  # nothing moved


def _flip_middle_byte(p: Path) -> None:
  b = bytearray(p.read_bytes())
  b[len(b) // 2] ^= 0xFF
  p.write_bytes(bytes(b))


def _corrupt(step_dir: Path, how: str) -> None:
  if how == "flip_array_bytes":   # one byte of the largest array chunk (zstd data)
    data = max(step_dir.glob("state/ocdbt.process_0/d/*"), key=lambda p: p.stat().st_size)
    _flip_middle_byte(data)
  elif how == "truncate_all":     # every file cut to half its size, as a killed copy would
    for p in _files(step_dir):
      with open(p, "r+b") as f:
        f.truncate(p.stat().st_size // 2)
  elif how == "empty_metadata":
    (step_dir / "state" / "_METADATA").write_bytes(b"")
  elif how == "delete_arrays":
    for p in step_dir.glob("state/ocdbt.process_0/d/*"):
      p.unlink()
  else:
    raise ValueError(how)


@pytest.mark.parametrize("how, reason", [
    # Measured: orbax reads this back without error but with wrong numbers; the CRC catches it.
    ("flip_array_bytes", "fails its CRC-32 check"),
    ("truncate_all", "Error"),
    ("empty_metadata", "JSONDecodeError"),
    ("delete_arrays", "Error"),
])
def test_corrupt_latest_checkpoint_falls_back_to_the_previous_one(tmp_path, how, reason):
  d = tmp_path / "ck"
  c = ckpt_lib.Checkpointer(str(d), keep=3)
  for s in (1, 2, 3):
    c.save(s, _state(float(s)), {"chunk": s})
  _corrupt(d / "3", how)
  c = ckpt_lib.Checkpointer(str(d), keep=3)   # a fresh process would reopen it
  with pytest.warns(UserWarning) as rec:
    step, state, meta = c.restore_latest(_state())
  msgs = [str(w.message) for w in rec if "could not be restored" in str(w.message)]
  assert len(msgs) == 1, [str(w.message) for w in rec]
  assert f"checkpoint {d / '3'} could not be restored" in msgs[0] and reason in msgs[0]
  assert f"moved it to {d}_corrupt/3 and resumed from step 2" in msgs[0]
  assert step == 2 and meta == {"chunk": 2}
  _assert_same(state, _state(2.0))
  # The bad step is kept aside, and training can write step 3 again.
  assert c.steps() == [1, 2] and (tmp_path / "ck_corrupt" / "3").is_dir()
  c.save(3, _state(30.0), {"chunk": 3})
  assert c.steps() == [1, 2, 3]
  _assert_same(c.restore_latest(_state())[1], _state(30.0))


def test_all_checkpoints_unreadable_raises_and_moves_nothing(tmp_path):
  d = tmp_path / "ck"
  c = ckpt_lib.Checkpointer(str(d), keep=3)
  for s in (1, 2):
    c.save(s, _state(float(s)), {"chunk": s})
    _corrupt(d / str(s), "flip_array_bytes")
  with pytest.raises(ckpt_lib.CheckpointError) as e:
    ckpt_lib.Checkpointer(str(d)).restore_latest(_state())
  assert "none of the 2 checkpoints" in str(e.value) and "step 2: ValueError" in str(e.value)
  assert "step 1: ValueError" in str(e.value)
  assert sorted(os.listdir(d)) == ["1", "2"] and not (tmp_path / "ck_corrupt").exists()


def test_async_save_holds_the_state_of_its_call_through_a_donating_update(tmp_path):
  """save_async copies the state before it returns: a donating jitted update of the very
  arrays right after it (as the next chunk is) does not reach the checkpoint."""
  c = ckpt_lib.Checkpointer(str(tmp_path / "ck"), keep=2)
  state = jax.tree.map(jnp.copy, _state())   # arrays of this test alone (donated below)
  c.save_async(1, state, {"chunk": 1})
  assert c.in_flight_step == 1
  bump = jax.jit(lambda s: jax.tree.map(lambda x: x if ckpt_lib.is_key(x) else x + 1, s),
                 donate_argnums=0)
  bumped = bump(state)
  c.wait()
  assert c.in_flight_step is None and c.steps() == [1]
  _assert_same(c.restore_latest(_state(9.0))[1], _state())
  np.testing.assert_array_equal(np.asarray(bumped["params"]["w"]), np.arange(1000) + 1)
  c.close()


@pytest.mark.parametrize("room", [True, False])
def test_staged_save_holds_the_state_of_its_call_through_a_donating_update(tmp_path,
                                                                           monkeypatch, room):
  """stage() copies the state on the device (or, without room for a second copy, to host
  memory) before it returns: a donating update of the very arrays dispatched right after
  it (the next chunk) does not reach the checkpoint that write_async then writes, and the
  device copies are dropped once written."""
  monkeypatch.setattr(ckpt_lib, "has_room_for_copy", lambda named: room)
  c = ckpt_lib.Checkpointer(str(tmp_path / "ck"), keep=2)
  state = jax.tree.map(jnp.copy, _state())
  staged = c.stage(state, {"chunk": 1})
  assert isinstance(staged[0], ckpt_lib._OnDevice) == room
  bump = jax.jit(lambda s: jax.tree.map(lambda x: x if ckpt_lib.is_key(x) else x + 1, s),
                 donate_argnums=0)
  bumped = bump(state)
  c.write_async(1, staged)
  c.wait()
  assert c.steps() == [1]
  _assert_same(c.restore_latest(_state(9.0))[1], _state())
  np.testing.assert_array_equal(np.asarray(bumped["params"]["w"]), np.arange(1000) + 1)
  if room:
    with pytest.raises(RuntimeError, match="written twice"):
      staged[0].take()
  c.close()


def test_room_for_a_second_copy_reads_the_devices_memory_statistics(monkeypatch):
  """A device whose memory_stats leave less than the state's bytes free (within 90% of its
  limit) has no room; one without statistics (a CPU) has."""
  x = jnp.zeros(1000, jnp.float32)   # 4000 bytes on the one CPU device
  named = [("a", x)]
  assert ckpt_lib.has_room_for_copy(named)
  device = x.sharding.device_set.pop()
  for limit, in_use, room in ((10_000, 4_000, True), (10_000, 6_000, False)):
    monkeypatch.setattr(type(device), "memory_stats",
                        lambda self, l=limit, u=in_use: {"bytes_limit": l, "bytes_in_use": u})
    assert ckpt_lib.has_room_for_copy(named) == room, (limit, in_use)


def test_async_save_whose_write_fails_leaves_the_previous_checkpoint_restorable(tmp_path,
                                                                               monkeypatch):
  """A background write that fails half-way (files of step 2 already in its tmp directory):
  `wait` raises the write's error, the half-written step is removed, and step 1 restores,
  in this process and in a fresh one; the next save works."""
  d = tmp_path / "ck"
  c = ckpt_lib.Checkpointer(str(d), keep=3)
  c.save_async(1, _state(1.0), {"chunk": 1})
  c.wait()
  real_save = c._manager.save

  def half_written(step, *args, **kwargs):
    part = d / f"{step}{ckpt_lib.TMP_SUFFIX}"
    (part / "state").mkdir(parents=True)
    (part / "state" / "_METADATA").write_bytes(b"{")
    raise RuntimeError("write interrupted")
  monkeypatch.setattr(c._manager, "save", half_written)
  c.save_async(2, _state(2.0), {"chunk": 2})   # returns: the write runs in the background
  with pytest.raises(RuntimeError, match="write interrupted"):
    c.wait()
  assert os.listdir(d) == ["1"] and c.steps() == [1]
  for reader in (c, ckpt_lib.Checkpointer(str(d))):
    step, state, meta = reader.restore_latest(_state())
    assert step == 1 and meta == {"chunk": 1}
    _assert_same(state, _state(1.0))
  monkeypatch.setattr(c._manager, "save", real_save)
  c.save_async(2, _state(2.0), {"chunk": 2})
  c.close()   # waits for the write
  assert ckpt_lib.Checkpointer(str(d)).steps() == [1, 2]


_WRITER = """
import sys, numpy as np
from swil_jax import checkpoint as ck
c = ck.Checkpointer(sys.argv[1], keep=3)
c.save(1, {"x": np.zeros(10, np.float32)}, {"chunk": 1})
print("saved 1", flush=True)
c.save_async(2, {"x": np.random.default_rng(0).random(60_000_000).astype(np.float32)},
             {"chunk": 2})
c.wait()
print("saved 2", flush=True)
"""


def test_write_killed_midway_leaves_the_previous_checkpoint_intact(tmp_path):
  """A real SIGKILL while a background save (save_async) writes a 240 MB step: the step
  never appears, the previous one restores."""
  d = tmp_path / "ck"
  p = subprocess.Popen([sys.executable, "-c", _WRITER, str(d)], stdout=subprocess.PIPE,
                       stderr=subprocess.DEVNULL, text=True,
                       env=dict(os.environ, JAX_PLATFORMS="cpu"))
  assert p.stdout.readline().strip() == "saved 1"
  deadline = time.time() + 60
  while not glob.glob(str(d / ("2" + ckpt_lib.TMP_SUFFIX + "*"))) and time.time() < deadline:
    time.sleep(0.005)
  p.send_signal(signal.SIGKILL)
  p.wait()
  assert p.returncode == -signal.SIGKILL
  assert not (d / "2").exists(), "the kill came after the write was complete"
  assert glob.glob(str(d / ("2" + ckpt_lib.TMP_SUFFIX + "*")))  # the half-written step
  c = ckpt_lib.Checkpointer(str(d))
  assert os.listdir(d) == ["1"]           # the leftover was removed when reopened
  step, state, meta = c.restore_latest({"x": np.ones(10, np.float32)})
  assert step == 1 and meta == {"chunk": 1}
  np.testing.assert_array_equal(state["x"], np.zeros(10, np.float32))


def _tb_events(tb_dir: Path) -> list:
  """(file, step, kind) of every event in the TFRecord event files under tb_dir."""
  import struct
  from tensorboardX.proto import event_pb2
  out = []
  for f in sorted(tb_dir.iterdir()):
    data, i = f.read_bytes(), 0
    while i < len(data):
      (n,) = struct.unpack("<Q", data[i:i + 8])
      e = event_pb2.Event.FromString(data[i + 12:i + 12 + n])
      i += 12 + n + 4
      kind = ("start" if e.HasField("session_log") else
              "scalar" if e.HasField("summary") else "other")
      out.append((f.name, e.step, kind))
  return out


def test_tensorboard_hides_the_killed_runs_tail_on_resume(tmp_path):
  """After truncate_metrics(456), the new writer's first event is a session START at step
  457: TensorBoard then drops the older file's events from step 457 on."""
  from swil_jax.config import TrainConfig
  cfg = TrainConfig()
  run = runlog.RunDir(str(tmp_path / "r"), cfg=cfg, seeds=1, resume=False)
  for i, steps in enumerate((256, 456, 656), start=1):
    run.append_metrics({"chunk": i, "env_steps": steps, "q_loss": float(i)})
  run._tb.close()
  # tensorboardX names event files by the second (str(time.time())[:10]): wait until the
  # clock has left the first file's second, so the second writer gets a file of its own.
  first = next((tmp_path / "r" / "tb").iterdir()).name
  while f".tfevents.{str(time.time())[:10]}." in first:
    time.sleep(0.01)
  again = runlog.RunDir(str(tmp_path / "r"), cfg=cfg, seeds=1, resume=True)
  kept = again.truncate_metrics(456)
  assert [m["chunk"] for m in kept] == [1, 2]
  again.append_metrics({"chunk": 3, "env_steps": 656, "q_loss": 30.0})
  again._tb.close()
  events = _tb_events(tmp_path / "r" / "tb")
  files = sorted({f for f, _, _ in events})
  assert len(files) == 2
  # Two scalars ("chunk", "q_loss") per line.
  assert [s for f, s, k in events if f == files[0] and k == "scalar"] == [256, 256, 456, 456,
                                                                          656, 656]
  new = [(s, k) for f, s, k in events if f == files[1] and k != "other"]
  assert new == [(457, "start"), (656, "scalar"), (656, "scalar")]
  assert [json.loads(x)["q_loss"] for x in (tmp_path / "r" / "metrics.jsonl").read_text()
          .splitlines()] == [1.0, 2.0, 30.0]


# ============================================================================ part 2: the CLI

# 12 chunks of 400 env steps after a 256-step prefill; a checkpoint every chunk, 3 kept;
# evaluations at chunks 5, 10 and 12 (so a resume crosses an eval whose key must derive
# from the chunk index, not from how many evals this process ran). The env is point_goal
# (swil_jax/probe.py, pure jax.numpy; `goal_demos`): a CLI run compiles in ~8 s instead of
# inverted_pendulum's ~45 s (measured, cache cold) and traces in ~1 s instead of ~8 s (every
# run). A chunk takes 0.1-0.2 s (measured): the window in which the signal tests' signal
# lands, as it was with inverted_pendulum's 200-step chunks.
NUM_CHUNKS, CHUNK_STEPS, PREFILL = 12, 400, 256
TIMING = runlog.TIMING_KEYS   # wall-clock measurements: they differ between two runs


def tiny_config(demos: str) -> dict:
  return {
      "env": {"name": "point_goal", "backend": "positional", "episode_length": 50},
      "algo": "swil", "demos": demos, "num_demos": 4, "num_envs": 4,
      "total_steps": PREFILL + NUM_CHUNKS * CHUNK_STEPS, "learning_starts": PREFILL,
      "log_every": CHUNK_STEPS, "eval_every": 5 * CHUNK_STEPS, "checkpoint_every": CHUNK_STEPS,
      "keep_checkpoints": 3, "eval_episodes": 2, "buffer_size": 4000,
      "sac": {"batch_size": 32, "policy_hidden": [32, 32], "q_hidden": [32, 32]},
      "disc": {"batch_size": 32, "hidden": [32, 32]}, "reward": {"num_atoms": 32},
  }


@pytest.fixture(scope="module")
def cli(tmp_path_factory):
  """Runs `python -m swil_jax.train ARGS` with a shared persistent compilation cache (the
  suite's, tests/conftest.py, so a second suite run reuses these compiles too;
  tests/test_lock.py imports this fixture and compiles the same programs)."""
  from conftest import JAX_CACHE_DIR, FAST_COMPILE_FLAGS
  cache = JAX_CACHE_DIR or tmp_path_factory.mktemp("jax_cache")
  env = dict(os.environ, JAX_PLATFORMS="cpu", JAX_COMPILATION_CACHE_DIR=str(cache),
             JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS="0",
             JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES="0",
             XLA_FLAGS=FAST_COMPILE_FLAGS)
  cmd = [sys.executable, "-m", "swil_jax.train", "--no-progress"]

  class Cli:
    env = None   # the subprocesses' environment (tests/test_lock.py runs its own scripts)

    def run(self, *args, timeout=300):
      p = subprocess.run(cmd + [str(a) for a in args], capture_output=True, text=True,
                         timeout=timeout, env=env)
      return p.returncode, p.stdout, p.stderr

    def popen(self, *args, marked: bool = False):
      """marked: the CLI through _MARKED, which prints "chunk N starting" to stdout."""
      head = [sys.executable, "-c", _MARKED, "--no-progress"] if marked else cmd
      return subprocess.Popen(head + [str(a) for a in args],
                              stdout=subprocess.PIPE if marked else subprocess.DEVNULL,
                              stderr=subprocess.PIPE, text=True, env=env)
  Cli.env = env
  return Cli()


# The CLI, with a line on stdout right before each chunk is called (train()'s loop calls
# the `tracecache.Program` named "chunk"): a signal sent once "chunk N starting" is read
# arrives while chunk N is in flight.
_MARKED = """
import sys
from swil_jax import cli, tracecache
call, n = tracecache.Program.__call__, [0]
def marked(self, *args, **kwargs):
  if self.name == "chunk":
    n[0] += 1
    print(f"chunk {n[0]} starting", flush=True)
  return call(self, *args, **kwargs)
tracecache.Program.__call__ = marked
sys.exit(cli.main(sys.argv[1:]))
"""


@pytest.fixture(scope="module")
def full_run(cli, goal_demos, tmp_path_factory):
  """The uninterrupted reference run (and its config file)."""
  root = tmp_path_factory.mktemp("runs")
  cfg_file = root / "tiny.json"
  cfg_file.write_text(json.dumps(tiny_config(goal_demos)))
  rc, _, err = cli.run("--config", cfg_file, "--out", root / "full")
  assert rc == 0, err[-3000:]
  return root / "full", cfg_file


def _metrics(run: Path) -> list[dict]:
  return [json.loads(x) for x in (run / "metrics.jsonl").read_text().splitlines()]


def _untimed(lines: list[dict]) -> list[dict]:
  return [{k: v for k, v in m.items() if k not in TIMING} for m in lines]


# The resume tests that send no signal run the CLI in this process (conftest.run_cli), so
# they reuse this process's imports; their programs are those of the subprocess runs (the
# same flags, x64 off), so they load from the persistent cache and compute what the
# subprocesses compute, bitwise.


def _restore_raw(path: Path) -> dict:
  import orbax.checkpoint as ocp
  with ocp.StandardCheckpointer() as c:
    return jax.tree.map(np.asarray, c.restore(str(path.resolve())))


def _assert_bitwise(a: dict, b: dict):
  la, lb = jax.tree_util.tree_leaves_with_path(a), jax.tree_util.tree_leaves_with_path(b)
  assert [p for p, _ in la] == [p for p, _ in lb]
  for (p, x), (_, y) in zip(la, lb):
    assert x.dtype == y.dtype and x.shape == y.shape, jax.tree_util.keystr(p)
    np.testing.assert_array_equal(x, y, err_msg=jax.tree_util.keystr(p))


def _assert_same_as_full(run: Path, full: Path):
  """Metrics (less timings), final eval and policy params equal, bitwise."""
  lines = _metrics(run)
  assert [m["chunk"] for m in lines] == list(range(1, NUM_CHUNKS + 1))  # no gaps, no duplicates
  assert [m["env_steps"] for m in lines] == [PREFILL + CHUNK_STEPS * (i + 1)
                                             for i in range(NUM_CHUNKS)]
  assert _untimed(lines) == _untimed(_metrics(full))
  s, f = (json.loads((r / "summary.json").read_text()) for r in (run, full))
  for k in ("env_steps", "eval_return_mean_per_seed", "eval_return_std_per_seed",
            "normalized_return_per_seed"):
    assert s[k] == f[k], k
  _assert_bitwise(_restore_raw(run / "policy"), _restore_raw(full / "policy"))
  # The whole final train state (replay, env state, SAC, atoms, PRNG key) too.
  _assert_bitwise(_restore_raw(run / "checkpoints" / str(NUM_CHUNKS) / "state"),
                  _restore_raw(full / "checkpoints" / str(NUM_CHUNKS) / "state"))


def _finished_steps(ck: Path) -> list[int]:
  return sorted(int(p.name) for p in ck.iterdir() if p.name.isdigit()) if ck.is_dir() else []


def test_full_run_keeps_the_last_3_checkpoints(full_run):
  full, _ = full_run
  assert sorted(os.listdir(full / "checkpoints")) == ["10", "11", "12"]
  assert len(_metrics(full)) == NUM_CHUNKS
  evals = [m["chunk"] for m in _metrics(full) if "eval_return_mean" in m]
  assert evals == [5, 10, 12]


def test_full_run_records_where_its_wall_time_went(full_run):
  """summary.json: the wall and its parts (adding up to it), the time to the first chunk and
  the compilation cache the CLI used (the suite's); every metrics line its chunk's device
  seconds, each evaluation's and checkpoint's seconds, and the run's wall clock so far."""
  from conftest import JAX_CACHE_DIR
  full, _ = full_run
  s = json.loads((full / "summary.json").read_text())
  parts = s["time_breakdown"]
  assert set(parts) == set(runlog.TIME_PARTS) | {"other"}
  assert abs(sum(parts.values()) - s["wall_seconds"]) < 1e-6
  assert all(v >= 0 for k, v in parts.items() if k != "other")
  # (evaluations may round to 0 here: a 2-episode eval is ready as soon as its chunk is)
  assert all(parts[k] > 0 for k in ("setup", "compile_init", "init", "compile_chunk",
                                    "compile_evaluate", "chunks", "checkpoints", "logging",
                                    "finish"))
  assert parts["restore"] == 0 and 0 < s["seconds_to_first_chunk"] < s["wall_seconds"]
  assert s["compile_cache"] == (JAX_CACHE_DIR or None)
  assert s["init_seconds"] == parts["compile_init"] + parts["init"]
  lines = _metrics(full)
  assert abs(parts["chunks"] - sum(m["chunk_seconds"] for m in lines)) < 1e-9
  assert [m["chunk"] for m in lines if "eval_seconds" in m] == [5, 10, 12]
  assert all(m["checkpoint_seconds"] > 0 for m in lines)   # a checkpoint every chunk
  walls = [m["wall_seconds"] for m in lines]
  assert walls == sorted(walls) and walls[-1] < s["wall_seconds"]
  # each line's breakdown so far: its parts add up to its wall and only grow; a run killed
  # after a line keeps it (experiments/bench_wall_clock.py reads the last one)
  so_far = [runlog.breakdown_of(m) for m in lines]
  for m, b in zip(lines, so_far):
    assert set(b) == set(parts) and abs(sum(b.values()) - m["wall_seconds"]) < 1e-6
    assert m["seconds_to_first_chunk"] == s["seconds_to_first_chunk"]
  for a, b in zip(so_far, so_far[1:]):
    assert all(b[k] >= a[k] for k in runlog.TIME_PARTS)
  assert so_far[-1]["chunks"] == parts["chunks"]


def test_sigkill_then_resume_reproduces_the_uninterrupted_run_bitwise(cli, full_run, tmp_path):
  full, cfg_file = full_run
  rng = random.Random(7)
  kill_after = rng.randint(1, 6)       # the checkpoint that must exist before the kill
  delay = rng.uniform(0.0, 0.15)       # then a little later: mid-chunk, mid-save or mid-eval
  part = tmp_path / "part"
  p = cli.popen("--config", cfg_file, "--out", part)
  deadline = time.time() + 240
  while kill_after not in _finished_steps(part / "checkpoints"):
    assert p.poll() is None and time.time() < deadline, "run ended before the kill"
    time.sleep(0.01)
  time.sleep(delay)
  p.send_signal(signal.SIGKILL)
  p.wait()
  assert p.returncode == -signal.SIGKILL
  at_kill = (_finished_steps(part / "checkpoints"), len(_metrics(part)))
  assert not (part / "summary.json").exists(), f"the run finished before the kill: {at_kill}"

  rc, _, err = cli.run("--resume", "--out", part)
  assert rc == 0, (at_kill, err[-3000:])
  _assert_same_as_full(part, full)
  # The resume traced nothing: its programs came from the CLI's trace cache, which the full
  # run of the same config filled (swil_jax/tracecache.py), and it is the full run bitwise.
  tc = json.loads((part / "summary.json").read_text())["trace_cache"]
  assert tc["programs"] == dict.fromkeys(("init", "chunk", "evaluate"), "read"), tc
  assert Path(tc["directory"]).parent.name == "swil_jax-traces"
  events = [json.loads(x) for x in (part / "events.jsonl").read_text().splitlines()]
  resumed = [e for e in events if "resumed_from_chunk" in e]
  assert len(resumed) == 1 and resumed[0]["resumed_from_chunk"] == max(at_kill[0]), at_kill


def test_resume_falls_back_past_corrupt_checkpoints_and_still_matches(cli, full_run, tmp_path):
  # A subprocess, not cli.main: its stderr holds every message of the fallback. In a suite
  # worker, after other tests, the warnings recorded in process lacked checkpoint 11's
  # (seen in a fresh-clone run of the suite).
  full, _ = full_run
  run = tmp_path / "run"
  shutil.copytree(full, run)
  # Step 12: every file truncated to half. Step 11: one byte flipped in its largest array
  # chunk, which orbax alone reads back silently wrong (the CRC catches it).
  _corrupt(run / "checkpoints" / "12", "truncate_all")
  _corrupt(run / "checkpoints" / "11", "flip_array_bytes")
  rc, _, err = cli.run("--resume", "--out", run)
  assert rc == 0, err[-3000:]
  ck = run / "checkpoints"
  assert f"checkpoint {ck / '12'} could not be restored" in err
  assert f"checkpoint {ck / '11'} could not be restored" in err and "CRC-32" in err
  assert f"moved it to {ck}_corrupt/12 and resumed from step 10" in err
  assert sorted(os.listdir(run / "checkpoints_corrupt")) == ["11", "12"]
  assert sorted(os.listdir(ck)) == ["10", "11", "12"]   # 11 and 12 written anew
  _assert_same_as_full(run, full)
  # Chunks 11 and 12 really ran again (new timings); chunks 1-10 were kept as they were.
  new, old = _metrics(run), _metrics(full)
  assert [m["chunk_seconds"] for m in new[:10]] == [m["chunk_seconds"] for m in old[:10]]
  assert all(a["chunk_seconds"] != b["chunk_seconds"] for a, b in zip(new[10:], old[10:]))


def test_resume_without_any_checkpoint_starts_over_without_duplicate_lines(capsys, full_run,
                                                                           tmp_path):
  """Killed after logging chunk 1 but before its checkpoint finished."""
  full, _ = full_run
  run = tmp_path / "run"
  run.mkdir()
  shutil.copy(full / "config.json", run / "config.json")
  (run / "metrics.jsonl").write_text((full / "metrics.jsonl").read_text().splitlines()[0] + "\n"
                                     + '{"chunk": 2, "env_st')   # and a line cut mid-write
  (run / "checkpoints").mkdir()
  (run / "checkpoints" / ("1" + ckpt_lib.TMP_SUFFIX)).mkdir()   # an unfinished save
  rc, _, err = run_cli(capsys, "--no-progress", "--resume", "--out", run)
  assert rc == 0, err[-3000:]
  _assert_same_as_full(run, full)


def test_resume_of_a_run_killed_while_saving_its_policy(capsys, full_run, tmp_path):
  """The last checkpoint exists but policy/ and summary.json do not; and config.json was
  written before TrainConfig gained its `bc` section (an older run): resume fills the
  defaults, redoes the final evaluation with the same key and writes the same policy."""
  full, _ = full_run
  run = tmp_path / "run"
  shutil.copytree(full, run)
  shutil.rmtree(run / "policy")
  (run / "summary.json").unlink()
  stored = json.loads((run / "config.json").read_text())
  del stored["config"]["bc"]
  (run / "config.json").write_text(json.dumps(stored))
  rc, out, err = run_cli(capsys, "--no-progress", "--resume", "--out", run)
  assert rc == 0, err[-3000:]
  assert json.loads(out.splitlines()[-1])["eval_return_mean_per_seed"] == json.loads(
      (full / "summary.json").read_text())["eval_return_mean_per_seed"]
  _assert_same_as_full(run, full)
  assert (run / "metrics.jsonl").read_text() == (full / "metrics.jsonl").read_text()


def test_resume_with_a_larger_total_steps_continues_to_the_run_that_had_it(capsys, full_run,
                                                                           tmp_path):
  """A finished run with a budget of 10 chunks, continued by `--resume --total_steps` to
  full_run's 12: the run that had the 12 from the start, bitwise (the train state does not
  depend on total_steps; only the number of chunks does)."""
  full, cfg_file = full_run
  run = tmp_path / "run"
  short, total = PREFILL + 10 * CHUNK_STEPS, PREFILL + NUM_CHUNKS * CHUNK_STEPS
  rc, _, err = run_cli(capsys, "--no-progress", "--config", cfg_file, "--total_steps", short,
                       "--out", run)
  assert rc == 0, err[-3000:]
  assert [m["chunk"] for m in _metrics(run)] == list(range(1, 11))
  assert json.loads((run / "summary.json").read_text())["env_steps"] == short
  rc, _, err = run_cli(capsys, "--no-progress", "--resume", "--out", run, "--total_steps", total)
  assert rc == 0, err[-3000:]
  _assert_same_as_full(run, full)
  stored = json.loads((run / "config.json").read_text())["config"]
  assert stored == json.loads((full / "config.json").read_text())["config"]
  events = [json.loads(x) for x in (run / "events.jsonl").read_text().splitlines()]
  assert {"total_steps": total, "stored_total_steps": short} in [
      {k: e[k] for k in ("total_steps", "stored_total_steps") if k in e} for e in events]
  assert [e["resumed_from_chunk"] for e in events if "resumed_from_chunk" in e] == [10]


def test_divergence_stops_at_the_first_bad_chunk_and_keeps_good_checkpoints(capsys, full_run,
                                                                            tmp_path):
  """Continue the finished run for 2 more chunks with reward.scale 1e38: the TD target of
  a transition collected with it, ~1e38 * r, squared overflows float32, so chunk 13's
  q_loss is inf."""
  full, _ = full_run
  run = tmp_path / "run"
  shutil.copytree(full, run)
  stored = json.loads((run / "config.json").read_text())
  stored["config"]["reward"]["scale"] = 1e38
  stored["config"]["total_steps"] += 2 * CHUNK_STEPS
  (run / "config.json").write_text(json.dumps(stored))
  before = {p: p.read_bytes() for p in run.rglob("*") if p.is_file() and "events" not in p.name}
  rc, _, err = run_cli(capsys, "--no-progress", "--resume", "--out", run)
  assert rc == 3, err[-3000:]
  step = PREFILL + 13 * CHUNK_STEPS
  msg = next(x for x in err.splitlines() if x.startswith("error: "))
  head = (f"error: training diverged at env step {step} (chunk 13, env steps "
          f"{step - CHUNK_STEPS}-{step}): non-finite ")
  assert msg.startswith(head), msg
  quantities = msg[len(head):].split(" in seed index ")[0].split(", ")
  assert "q_loss" in quantities and "params" in quantities, quantities  # seen: params, q_loss
  assert "in seed index 0; nothing was logged or checkpointed for this chunk" in msg
  assert msg.endswith(f"last good checkpoint: chunk 12 ({run / 'checkpoints'}/12)"), msg
  # Nothing but events.jsonl changed: no metrics line, no checkpoint 13, same policy/summary.
  after = {p: p.read_bytes() for p in run.rglob("*") if p.is_file() and "events" not in p.name}
  assert sorted(after) == sorted(before)
  assert [str(p) for p in before if "tb" not in p.parts and after[p] != before[p]] == []
  assert _finished_steps(run / "checkpoints") == [10, 11, 12]
  events = [json.loads(x) for x in (run / "events.jsonl").read_text().splitlines()]
  assert events[-1]["diverged"] == msg[len("error: "):] and events[-1]["env_steps"] == step


# ============================================================================ part 3: bad input

from swil_jax import cli as cli_lib  # noqa: E402  (`cli` is the fixture above)
from swil_jax import demos as demos_lib  # noqa: E402
from swil_jax import train  # noqa: E402
from swil_jax import config as config_lib  # noqa: E402


def _cfg(**d):
  base = {"env": {"name": "inverted_pendulum", "backend": "positional"}, "algo": "sac",
          "num_envs": 4, "total_steps": 2000, "learning_starts": 256, "buffer_size": 4000,
          "sac": {"batch_size": 32}}
  for k, v in d.items():
    base[k] = dict(base.get(k, {}), **v) if isinstance(v, dict) else v
  return config_lib.config_from_dict(base)


@pytest.mark.parametrize("changes, seeds, message", [
    ({"eval_episodes": 0}, 1, "eval_episodes must be a positive integer, got 0"),
    ({"keep_checkpoints": 0}, 1, "keep_checkpoints must be a positive integer, got 0"),
    ({"total_steps": -5}, 1, "total_steps must be a positive integer, got -5"),
    ({"log_every": 0}, 1, "log_every must be a positive integer, got 0"),
    ({"sac": {"batch_size": 0}}, 1, "sac.batch_size must be a positive integer, got 0"),
    ({"learning_starts": -1}, 1, "learning_starts must be a non-negative integer, got -1"),
    ({"buffer_size": 2}, 1, "buffer_size (2) must hold one step of all envs (num_envs=4)"),
    ({"sac": {"batch_size": 5000}}, 1, "sac.batch_size (5000) is larger than buffer_size (4000)"),
    # SWIL samples its update batch from the replay too.
    ({"algo": "swil", "learning_starts": 6000, "total_steps": 9000,
      "disc": {"batch_size": 5000}}, 1,
     "the imitation update batch max(disc.batch_size, reward.num_atoms) = 5000 is larger than "
     "buffer_size (4000)"),
    ({"algo": "swil", "learning_starts": 100}, 1,
     "learning_starts (100) must fill at least one batch"),
    ({"total_steps": 256}, 1, "total_steps (256) must exceed the prefill of learning_starts (256)"),
    ({"reward": {"offset": float("inf")}}, 1, "reward.offset must be finite, got inf"),
    ({"sac": {"q_lr": 0.0}}, 1, "sac.q_lr must be a positive number, got 0.0"),
    ({"reward": {"scale": float("nan")}}, 1, "reward.scale must be finite, got nan"),
    ({}, 0, "seeds must be a positive integer, got 0"),
])
def test_validate_rejects_bad_numbers(changes, seeds, message):
  with pytest.raises(config_lib.ConfigError) as e:
    train.validate(_cfg(**changes), seeds=seeds)
  assert message in str(e.value)


@pytest.mark.parametrize("d, message", [
    ({"num_env": 4}, "unknown config key 'num_env'; valid keys here: "),
    ({"env": {"nme": "hopper"}}, "unknown config key 'env.nme'"),
    ({"sac": 3}, "config key 'sac' must be a mapping, got 3"),
    ({"disc": {"hidden": "a,b"}}, "config key 'disc.hidden': cannot read ['a', 'b'] as tuple"),
])
def test_config_from_dict_rejects_unknown_keys_and_bad_shapes(d, message):
  with pytest.raises(config_lib.ConfigError) as e:
    config_lib.config_from_dict(d)
  assert message in str(e.value)


def _main(capsys, *argv) -> tuple[int, str]:
  """In-process CLI (no compile happens before these errors): (exit code, stderr)."""
  try:
    code = cli_lib.main([str(a) for a in argv])
  except SystemExit as e:
    code = e.code
  return code, capsys.readouterr().err


def test_cli_config_file_errors(capsys, tmp_path):
  f = tmp_path / "c.json"
  f.write_text(json.dumps({"env": {"name": "inverted_pendulum"}, "sac": {"gamma": 0.9}}))
  assert _main(capsys, "--config", f) == (2, "error: unknown config key 'sac.gamma'; valid keys "
                                             "here: " + ", ".join(sorted(
                                                 f.name for f in __import__("dataclasses").fields(
                                                     train.config_lib.SACConfig))) + "\n")
  f.write_text('{"num_envs": 4,')
  code, err = _main(capsys, "--config", f)
  assert code == 2 and err.startswith(f"error: cannot read --config {f}: Expecting")
  code, err = _main(capsys, "--config", tmp_path / "missing.json")
  assert code == 2 and "cannot read --config" in err and "No such file" in err


def test_cli_resume_errors(capsys, tmp_path):
  assert _main(capsys, "--resume") == (2, "error: --resume needs --out (the run directory to "
                                          "continue)\n")
  code, err = _main(capsys, "--resume", "--out", tmp_path)
  assert code == 2 and f"--resume: {tmp_path / 'config.json'} does not exist" in err
  (tmp_path / "config.json").write_text('{"config": {"num_envs": ')
  code, err = _main(capsys, "--resume", "--out", tmp_path)
  assert code == 2 and f"--resume: cannot read {tmp_path / 'config.json'}: JSONDecodeError" in err
  code, err = _main(capsys, "--resume", "--out", tmp_path, "--num_envs", "8", "--seeds", "2",
                    "--total_steps", "9000")   # a larger budget is the one override taken
  assert code == 2 and "with its stored config.json; drop --num_envs, --seeds\n" in err


def _snapshot(d: Path) -> dict:
  """Every file's bytes and mtime, and every directory's mtime (d's own included: creating
  and removing a file inside a directory changes it)."""
  return {p: (p.read_bytes() if p.is_file() else None, p.stat().st_mtime_ns)
          for p in [d, *sorted(d.rglob("*"))]}


def test_existing_run_dir_is_refused_and_left_untouched(capsys, full_run, tmp_path):
  full, cfg_file = full_run
  before = _snapshot(full)
  code, err = _main(capsys, "--config", cfg_file, "--out", full)
  assert code == 2 and f"run directory {full} already exists and is not empty; pass --resume" in err
  with pytest.raises(FileExistsError, match="nothing was overwritten"):
    train.train(config_lib.config_from_dict(json.loads(cfg_file.read_text())), out_dir=str(full))
  assert _snapshot(full) == before and sorted(os.listdir(full)) == sorted(
      {p.relative_to(full).parts[0] for p in before if p != full})
  # A regular file where the run directory should be.
  f = tmp_path / "somefile"
  f.write_text("x")
  code, err = _main(capsys, "--config", cfg_file, "--out", f)
  assert code == 2 and "exists and is not a directory" in err and f.read_text() == "x"
  # Resuming with a config that differs names the differing fields.
  changed = config_lib.config_from_dict(dict(json.loads(cfg_file.read_text()), num_envs=8))
  with pytest.raises(config_lib.ConfigError, match=r"num_envs: stored 4, given 8"):
    train.train(changed, out_dir=str(full), resume=True)
  assert _snapshot(full) == before
  with pytest.raises(config_lib.ConfigError, match=r"seeds: stored 1, given 2"):
    train.train(config_lib.config_from_dict(json.loads(cfg_file.read_text())), seeds=2,
                out_dir=str(full), resume=True)
  assert _snapshot(full) == before


@pytest.fixture
def no_env(monkeypatch):
  """Makes building an env an error: what must fail first then fails first."""
  def boom(*a, **k):
    raise AssertionError("the env was built before the demo error")
  monkeypatch.setattr(train.rollout, "make_env", boom)


def _demo_copy(src: str, dst: Path) -> Path:
  shutil.copytree(src, dst)
  return dst


@pytest.mark.parametrize("setup, env_name, message", [
    ("missing", "inverted_pendulum", "demo directory does not exist"),
    ("truncate_npz", "inverted_pendulum", "demos.npz: unreadable or corrupt npz"),
    ("garbage_npz", "inverted_pendulum", "demos.npz is not a NumPy .npz archive; it starts with"),
    ("truncate_json", "inverted_pendulum", "metadata.json: unreadable or corrupt JSON"),
    ("ok", "hopper", "field 'env': is 'inverted_pendulum' but demos for 'hopper' were requested"),
    ("too_few", "inverted_pendulum", "with num_demos=10, subsample=1: asked for 10 trajectories "
                                     "but the demos (inverted_pendulum) hold only 4"),
])
def test_demo_file_errors_come_before_the_env_is_built(pendulum_demos, tmp_path, no_env, setup,
                                                       env_name, message):
  d = tmp_path / "demos"
  if setup != "missing":
    _demo_copy(pendulum_demos, d)
  npz, meta = d / demos_lib.DEMOS_FILE, d / demos_lib.METADATA_FILE
  if setup == "truncate_npz":
    with open(npz, "r+b") as f:
      f.truncate(npz.stat().st_size // 2)
  elif setup == "garbage_npz":
    npz.write_bytes(random.Random(0).randbytes(npz.stat().st_size))
  elif setup == "truncate_json":
    meta.write_text(meta.read_text()[:50])
  cfg = _cfg(algo="swil", demos=str(d), env={"name": env_name, "backend": "mjx"},
             num_demos=10 if setup == "too_few" else 4)
  with pytest.raises(demos_lib.DemoError) as e:
    train.train(cfg)
  assert message in str(e.value)


def test_cli_demo_error_exits_2_before_building_the_env(capsys, tmp_path, no_env):
  code, err = _main(capsys, "--env", "hopper", "--algo", "swil", "--demos", tmp_path / "none")
  assert code == 2 and err == f"error: {tmp_path / 'none'}: demo directory does not exist\n"


@pytest.mark.parametrize("obs, act, message", [
    (5, 1, "field 'observations' has O=5 but the env inverted_pendulum (positional) has 4"),
    (4, 2, "field 'actions' has A=2 but the env inverted_pendulum (positional) has 1"),
])
def test_demo_sizes_must_match_the_env(tmp_path, obs, act, message):
  """Checked right after the env is built (the demo file carries the sizes, the env the truth)."""
  rng = np.random.default_rng(0)
  n = 50
  t = dict(observation=rng.normal(size=(n, obs)).astype(np.float32),
           action=rng.uniform(-1, 1, (n, act)).astype(np.float32),
           reward=np.ones(n, np.float32),
           next_observation=rng.normal(size=(n, obs)).astype(np.float32),
           termination=np.zeros(n, np.float32), truncation=np.eye(1, n, n - 1)[0].astype(np.float32))
  from swil_jax.types import Transition
  demos_lib.save_demos(tmp_path / "d", Transition(**t), np.zeros(n, np.int32),
                       {"env": "inverted_pendulum", "backend": "positional", "produced_by": "test"})
  cfg = _cfg(algo="swil", demos=str(tmp_path / "d"), num_demos=1,
             disc={"batch_size": 32}, reward={"num_atoms": 32})
  with pytest.raises(demos_lib.DemoError) as e:
    train.train(cfg)
  assert str(e.value) == f"{tmp_path / 'd' / demos_lib.DEMOS_FILE}: {message}"


def test_shard_envs_needs_num_envs_divisible_by_the_device_count():
  """Two real (forced) CPU devices; rejected by validate(), before anything is compiled
  (JAX_LOG_COMPILES=1: JAX logs "Compiling ..." to stderr for every XLA compilation)."""
  p = subprocess.run([sys.executable, "-m", "swil_jax.train", "--env", "inverted_pendulum",
                      "--backend", "positional", "--algo", "sac", "--shard_envs", "true",
                      "--num_envs", "3", "--learning_starts", "300"],
                     capture_output=True, text=True, timeout=120,
                     env=dict(os.environ, JAX_PLATFORMS="cpu", JAX_LOG_COMPILES="1",
                              XLA_FLAGS=os.environ.get("XLA_FLAGS", "")
                              + " --xla_force_host_platform_device_count=2"))
  assert p.returncode == 2, p.stderr[-2000:]
  assert "error: shard_envs over 2 devices needs multiples of 2: num_envs (3) are not" in p.stderr
  assert "Compiling " not in p.stderr, p.stderr[-2000:]


# ============================================================================ part 4: cluster
# Preemption (SIGTERM / SIGINT) and a full disk (docs/cluster.md).

from swil_jax import preempt  # noqa: E402


def test_stop_on_signal_records_the_first_signal_and_restores_the_handlers():
  before = {s: signal.getsignal(s) for s in preempt.SIGNALS}
  with preempt.StopOnSignal() as stop:
    assert stop.active and not stop.requested
    os.kill(os.getpid(), signal.SIGTERM)   # handled at the next bytecode of this thread
    assert stop.signum == signal.SIGTERM and stop.name == "SIGTERM"
    os.kill(os.getpid(), signal.SIGTERM)   # repeated SIGTERMs are ignored
    assert stop.signum == signal.SIGTERM
    with pytest.raises(KeyboardInterrupt):  # Ctrl-C after a stop request: stop at once
      os.kill(os.getpid(), signal.SIGINT)
      time.sleep(1)
  assert {s: signal.getsignal(s) for s in preempt.SIGNALS} == before
  with preempt.StopOnSignal() as stop:
    os.kill(os.getpid(), signal.SIGINT)
    assert stop.name == "SIGINT"
  # Outside the main thread Python allows no handlers: the context does nothing.
  import threading
  seen = []
  t = threading.Thread(target=lambda: seen.append(preempt.StopOnSignal().__enter__().active))
  t.start()
  t.join()
  assert seen == [False]
  with preempt.StopOnSignal(enabled=False) as stop:   # multi-process runs
    assert not stop.active and signal.getsignal(signal.SIGTERM) == before[signal.SIGTERM]
  e = preempt.TrainingStopped("m", signum=signal.SIGTERM, chunk=3, progress_saved=False)
  assert e.exit_code == 128 + 15
  assert preempt.TrainingStopped("m", signum=2, chunk=3, progress_saved=True).exit_code == 0


def _wait_for_chunk(p: subprocess.Popen, chunk: int) -> None:
  """Reads the marked CLI's stdout until chunk `chunk` (1-based, of this process) starts."""
  for line in p.stdout:
    if line.strip() == f"chunk {chunk} starting":
      return
  raise AssertionError(f"run ended before chunk {chunk}: {p.stderr.read()[-3000:]}")


def _config_file(cfg_file: Path, dest: Path, **changes) -> Path:
  dest.write_text(json.dumps(dict(json.loads(cfg_file.read_text()), **changes)))
  return dest


def _events(run: Path) -> list[dict]:
  return [json.loads(x) for x in (run / "events.jsonl").read_text().splitlines()]


def test_sigterm_mid_chunk_checkpoints_that_boundary_and_resume_is_bitwise(cli, full_run,
                                                                          tmp_path):
  """Checkpoints every 4 chunks, SIGTERM while chunk 3 runs: chunk 3 is finished and logged,
  an off-schedule checkpoint 3 is written, exit 0; the resumed run is the uninterrupted one."""
  full, cfg_file = full_run
  cfg4 = _config_file(cfg_file, tmp_path / "every4.json", checkpoint_every=4 * CHUNK_STEPS)
  part = tmp_path / "part"
  p = cli.popen("--config", cfg4, "--out", part, marked=True)
  _wait_for_chunk(p, 3)
  p.send_signal(signal.SIGTERM)
  err = p.communicate(timeout=240)[1]
  assert p.returncode == 0, err[-3000:]
  stop = 3
  assert [m["chunk"] for m in _metrics(part)] == [1, 2, 3]
  assert _finished_steps(part / "checkpoints") == [stop]   # not on the every-4 schedule
  ck = part / "checkpoints"
  assert err.splitlines()[-1] == (
      f"stopped by SIGTERM at chunk {stop}/{NUM_CHUNKS} (env step {PREFILL + stop * CHUNK_STEPS}):"
      f" checkpoint {ck}/{stop}; resume with: python -m swil_jax.train --out {part} --resume")
  assert "SIGTERM received: stopping after the chunk in flight" in err
  assert _events(part)[-1]["stopped"] == "SIGTERM" and _events(part)[-1]["checkpoint"] == stop
  assert not (part / "summary.json").exists() and not (part / "policy").exists()

  rc, _, err = cli.run("--resume", "--out", part)
  assert rc == 0, err[-3000:]
  _assert_same_as_full(part, full)
  assert [e["resumed_from_chunk"] for e in _events(part) if "resumed" in e] == [stop]


def test_sigint_without_checkpoints_says_the_progress_is_lost(cli, full_run, tmp_path):
  """checkpoint_every=0: stop at the boundary, log it, exit 130 (128 + SIGINT) as a kill."""
  _, cfg_file = full_run
  cfg0 = _config_file(cfg_file, tmp_path / "none.json", checkpoint_every=0)
  run = tmp_path / "run"
  p = cli.popen("--config", cfg0, "--out", run, marked=True)
  _wait_for_chunk(p, 2)
  p.send_signal(signal.SIGINT)
  err = p.communicate(timeout=240)[1]
  assert p.returncode == 128 + signal.SIGINT, err[-3000:]
  stop = 2
  assert [m["chunk"] for m in _metrics(run)] == [1, 2]
  assert err.splitlines()[-1] == (
      f"stopped by SIGINT at chunk {stop}/{NUM_CHUNKS} (env step {PREFILL + stop * CHUNK_STEPS}); "
      "checkpoint_every=0 keeps no checkpoints, so this progress is lost: "
      f"`python -m swil_jax.train --out {run} --resume` starts over")
  assert _finished_steps(run / "checkpoints") == []
  assert _events(run)[-1] == dict(_events(run)[-1], stopped="SIGINT", chunk=stop, checkpoint=None)


# ---------------------------------------------------------------------------- a full disk

@pytest.fixture
def small_disk(tmp_path):
  """A real 4 MB tmpfs at tmp_path/disk (unmounted afterwards); skipped where mounting is
  not permitted (it needs root or CAP_SYS_ADMIN)."""
  d = tmp_path / "disk"
  d.mkdir()
  try:
    p = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=4m", "tmpfs", str(d)],
                       capture_output=True, text=True, timeout=30)
  except (OSError, subprocess.TimeoutExpired) as e:
    pytest.skip(f"cannot mount a size-limited tmpfs: {e}")
  if p.returncode != 0:
    pytest.skip(f"cannot mount a size-limited tmpfs (needs root or CAP_SYS_ADMIN): "
                f"{p.stderr.strip() or p.returncode}")
  yield d
  subprocess.run(["umount", "-l", str(d)], capture_output=True, timeout=30)


def _free(d: Path) -> int:
  st = os.statvfs(d)
  return st.f_bavail * st.f_frsize


def _fill(disk: Path, leave: int = 0) -> Path:
  """Writes a ballast file until only about `leave` bytes of `disk` are free."""
  import errno
  ballast = disk / "ballast"
  fd = os.open(ballast, os.O_WRONLY | os.O_CREAT | os.O_APPEND)
  try:
    block = b"\1" * (1 << 16)
    while (n := _free(disk) - leave) > 0:
      os.write(fd, block[:n])
  except OSError as e:
    if e.errno != errno.ENOSPC:
      raise
  finally:
    os.close(fd)
  return ballast


def test_is_disk_full_knows_the_errors_python_and_tensorstore_raise():
  import errno
  assert ckpt_lib.is_disk_full(OSError(errno.ENOSPC, "No space left on device"))
  assert ckpt_lib.is_disk_full(OSError(errno.EDQUOT, "Disk quota exceeded"))   # a quota
  # Measured on a tmpfs: what orbax's tensorstore raises (a ValueError, no errno).
  assert ckpt_lib.is_disk_full(ValueError(
      'RESOURCE_EXHAUSTED: Error writing "00000/0" in OCDBT database at local file "/x/": '
      "Failed to write 572722 bytes to file 14: No space left on device [os_error_code='28']"))
  try:
    try:
      raise OSError(errno.ENOSPC, "full")
    except OSError as inner:
      raise RuntimeError("wrapped") from inner
  except RuntimeError as outer:
    assert ckpt_lib.is_disk_full(outer)
  assert not ckpt_lib.is_disk_full(OSError(errno.EACCES, "Permission denied"))
  assert not ckpt_lib.is_disk_full(ValueError("DATA_LOSS: something else"))
  assert ckpt_lib.state_bytes(_state()) == 1000 * 4 + 12 * 4 + 4 + 3 + 2 * 2 * 4


def test_checkpoint_save_on_a_full_disk_keeps_the_previous_and_frees_the_partial(small_disk):
  d = small_disk / "ck"
  c = ckpt_lib.Checkpointer(str(d), keep=3)
  c.save(1, _state(1.0), {"chunk": 1})
  big = {"x": np.random.default_rng(0).random(300_000).astype(np.float32)}   # 1.2 MB
  ballast = _fill(small_disk, leave=500_000)
  free_before = _free(small_disk)
  with pytest.raises(ckpt_lib.DiskFull) as e:
    c.save(2, big, {"chunk": 2})
  msg = str(e.value)
  assert msg.startswith(f"no space left on device while saving checkpoint 2 to {d}: a checkpoint "
                        "of this run takes up to 1.2 MB (1 arrays; orbax compresses them)")
  assert "keep_checkpoints=3 up to 4 checkpoints exist while one is saved (4.8 MB)" in msg
  assert "the previous checkpoints (1) are intact" in msg
  assert os.listdir(d) == ["1"] and _free(small_disk) == free_before   # the partial is gone
  step, state, meta = ckpt_lib.Checkpointer(str(d)).restore_latest(_state())
  assert step == 1 and meta == {"chunk": 1}
  _assert_same(state, _state(1.0))
  ballast.unlink()   # space freed: the same step saves and restores
  c.save(2, big, {"chunk": 2})
  assert c.steps() == [1, 2]
  np.testing.assert_array_equal(c.restore(2, big)[0]["x"], big["x"])


def test_run_dir_writes_on_a_full_disk_raise_and_leave_the_files_as_they_were(small_disk):
  """metrics, events, TensorBoard and the policy: DiskFull, nothing half-written, no hang
  (tensorboardX's own writer thread died here and blocked the next write forever)."""
  from types import SimpleNamespace
  from swil_jax.config import TrainConfig
  run = runlog.RunDir(str(small_disk / "run"), cfg=TrainConfig(), seeds=1, resume=False)
  run.state_bytes = 123_000_000
  run.append_metrics({"chunk": 1, "env_steps": 100, "q_loss": 1.0})
  run.log_event({"resumed": False})
  before = {p: p.read_bytes() for p in run.path.rglob("*") if p.is_file()}
  ballast = _fill(small_disk)
  for write, what, path in [
      (lambda: run.append_metrics({"chunk": 2, "env_steps": 200, "q_loss": 2.0, "pad": "x" * 9000}),
       "the metrics line of chunk 2", run.metrics_path),
      (lambda: run.log_event({"pad": "x" * 9000}), "an event", run.path / "events.jsonl"),
  ]:
    with pytest.raises(ckpt_lib.DiskFull) as e:
      write()
    assert str(e.value).startswith(f"no space left on device while writing {what} to {path} (")
    assert ("one checkpoint of this run takes up to 123.0 MB (keep_checkpoints=3: up to 492.0 MB"
            " while one is saved); the files already written are intact") in str(e.value)
  # A checkpoint saved in the background on the same full disk: a line that meets the full
  # disk reports the checkpoint's error (the save is what took the space), not its own.
  run.checkpointer.save_async(8, {"x": np.ones(300_000, np.float32)}, {"chunk": 8})
  with pytest.raises(ckpt_lib.DiskFull) as e:
    run.append_metrics({"chunk": 9, "env_steps": 900, "pad": "x" * 9000})
  assert str(e.value).startswith("no space left on device while saving checkpoint 8 to "
                                 f"{run.checkpointer.directory}: a checkpoint of this run takes "
                                 "up to 1.2 MB"), str(e.value)
  assert run.checkpointer.in_flight_step is None
  with pytest.raises(OSError, match="No space left"):   # raised, not a hang; append_metrics
    run._tb.add_scalars({f"s{i}": float(i) for i in range(2000)}, 300)   # makes it DiskFull
  assert {p: p.read_bytes() for p in run.path.rglob("*") if p.is_file()} == before
  # The policy (written last, when training ends): DiskFull and no policy/ left behind.
  weights = np.random.default_rng(0).random(100_000, np.float32)   # ones would compress to ~0
  result = SimpleNamespace(policy_params={"w": weights}, state={"w": jnp.asarray(weights)},
                           metrics=[{"env_steps": 100, "chunk_seconds": 1.0}],
                           eval_returns=np.ones((1, 2)), normalized_return=None)
  expert = SimpleNamespace(return_mean=None, directory=None)
  kw = dict(timing=runlog.TimeBreakdown(), expert=expert, obs_size=4, action_size=1)
  ballast.unlink()
  ballast = _fill(small_disk, leave=100_000)
  with pytest.raises(ckpt_lib.DiskFull, match=f"while writing the policy to {run.path / 'policy'}"
                                              r" \(0.4 MB\)"):
    run.finish(result, **kw)
  assert sorted(p.name for p in run.path.iterdir()) == ["checkpoints", "config.json",
                                                        "events.jsonl", "metrics.jsonl", "tb"]
  ballast.unlink()
  run.finish(result, **kw)
  assert (run.path / "summary.json").exists() and (run.path / "policy").is_dir()


def test_checkpoint_on_a_full_disk_stops_the_run_and_resume_finishes_it(cli, full_run,
                                                                       small_disk):
  """A real 4 MB tmpfs: once checkpoint 4 is on disk, a ballast file leaves 100 kB, less
  than a checkpoint (~240 kB here), so the (background) save of checkpoint 8 fails. Exit
  4, a message with the directory and sizes, chunks 1-8 logged, checkpoint 4 intact; with the ballast
  removed `--resume` restores 4 and ends equal to the uninterrupted run."""
  full, cfg_file = full_run
  cfg4 = _config_file(cfg_file, small_disk.parent / "every4.json",
                      checkpoint_every=4 * CHUNK_STEPS)
  run = small_disk / "run"
  p = cli.popen("--config", cfg4, "--out", run)
  deadline = time.time() + 240
  while 4 not in _finished_steps(run / "checkpoints"):
    assert p.poll() is None and time.time() < deadline, p.stderr.read()[-3000:]
    time.sleep(0.005)
  ballast = _fill(small_disk, leave=100_000)
  err = p.communicate(timeout=240)[1]
  assert p.returncode == 4, err[-3000:]
  ck = run / "checkpoints"
  # orbax's threads print tracebacks of the failed writes around it (seen: ~60 of them).
  lines = err.splitlines()
  at = [i for i, x in enumerate(lines) if x.startswith("error: ")]
  assert len(at) == 1 and lines[at[0]].startswith(
      f"error: no space left on device while saving checkpoint 8 to {ck}: a checkpoint of this "
      "run takes up to "), err[-3000:]
  assert " MB (" in lines[at[0]] and "the previous checkpoints (4) are intact" in lines[at[0]]
  assert lines[at[0] + 1] == ("free space, then continue with: "
                              f"python -m swil_jax.train --out {run} --resume")
  assert sorted(os.listdir(ck)) == ["4"]   # no half-written step left
  # Checkpoint 8 is written in the background while chunk 9 runs; its error stops the run
  # at the next line (or at checkpoint 12's copy): lines 1-8 and perhaps a few more.
  logged = len(_metrics(run))
  assert 8 <= logged < NUM_CHUNKS
  assert [m["chunk"] for m in _metrics(run)] == list(range(1, logged + 1))
  assert _untimed(_metrics(run)) == _untimed(_metrics(full)[:logged])

  ballast.unlink()
  rc, _, err = cli.run("--resume", "--out", run)
  assert rc == 0, err[-3000:]
  _assert_same_as_full(run, full)
  assert [e["resumed_from_chunk"] for e in _events(run) if "resumed" in e] == [4]

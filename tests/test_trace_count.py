"""The training step (`chunk`, the scan over update periods) and `evaluate` are traced,
hence compiled, once per run: repeated calls with same-shaped inputs reuse the program.

A retrace (a weak type, a Python scalar or a new pytree structure sneaking into the
carried state or the eval keys) would compile the whole scan again on every call; on
CPU that is seconds to minutes per chunk. Traces are counted on the Python side: the
functions `offpolicy.make_train` returns are wrapped with counters before `jax.jit` sees
them (test_policy.counting_train). The 2-seed run is test_policy.py's tiny run (the same
TINY_SAC, the same process: conftest.XDIST_GROUPS), trained with the counters on.
"""
import dataclasses
import json

import jax
import numpy as np
import pytest

from swil_jax import rollout, train
from swil_jax import demos as demos_lib
from conftest import TINY_SAC
from swil_jax import runlog
from swil_jax import tracecache
from test_policy import SEEDS, counting_train, tiny_run
from test_train import strip_time

# 3 chunks of 32 env steps after a 32-step prefill, an evaluation after each chunk.
TINY = TINY_SAC


def _check_traced_once(r, traces):
  assert r.schedule.num_chunks == 3 and len(r.metrics) == 3
  assert all("eval_return_mean" in m for m in r.metrics)   # evaluate ran 3 times
  assert traces == {"init": 1, "chunk": 1, "evaluate": 1}


def test_train_traces_chunk_and_evaluate_once(tmp_path_factory):
  run = tiny_run(tmp_path_factory)
  assert SEEDS == 2
  _check_traced_once(run.result, run.traces)


# 1 seed is the same program without the leading seed axis; slow-marked for the suite's time.
@pytest.mark.slow
def test_train_traces_chunk_and_evaluate_once_one_seed(monkeypatch):
  r, counts, _ = counting_train(TINY, monkeypatch, seeds=1)
  _check_traced_once(r, dict(counts))


def test_compiled_pipeline_reuses_its_programs_for_same_shaped_inputs(tmp_path_factory):
  # The compiled pipeline train() ran, called here through jit's own dispatch (train()
  # ran its chunks through an AOT-compiled chunk): a fresh init, then each chunk's output
  # state is the next call's input.
  run = tiny_run(tmp_path_factory)
  pipe, counts = run.pipe, run.counts
  env = rollout.make_env(TINY.env)
  o, a = rollout.obs_size(env), rollout.action_size(env)
  expert = demos_lib.load_expert(TINY, o, a).transitions
  keys, eval_keys = train.seed_keys(0, SEEDS)
  state = pipe.init(keys, expert)
  returns = []
  for c in range(3):
    state, m = pipe.chunk(state, expert)   # the state carried out is the next call's input
    k = jax.vmap(jax.random.fold_in, in_axes=(0, None))(eval_keys, c + 1)
    returns.append(np.asarray(pipe.evaluate(state, k)))
    # Each chunk and evaluation waited for, one after the other: train()'s line of the chunk
    # holds the same numbers.
    line = run.result.metrics[c]
    for name, v in jax.device_get(m).items():
      assert np.asarray(v, np.float64).tolist() == line[name + "_per_seed"], (c, name)
    assert returns[-1].mean(axis=1).tolist() == line["eval_return_per_seed"]
  assert all(np.all(np.isfinite(r)) for r in returns)
  # The calls of train() and of this test, one trace each.
  assert dict(counts) == {"init": 1, "chunk": 1, "evaluate": 1}
  assert pipe.chunk._cache_size() == 1 and pipe.evaluate._cache_size() == 1
  # The same chunks as train()'s run: the same returns at each chunk's evaluation.
  np.testing.assert_array_equal(returns[-1], run.result.eval_returns)
  # A differently shaped input is a new trace (the counter does see retraces); traced
  # only, not compiled.
  pipe.evaluate.trace(jax.tree.map(lambda x: x[:1], state), k[:1])
  assert counts["evaluate"] == 2


def test_the_loop_one_chunk_ahead_logs_what_the_loop_that_waits_logs(tmp_path_factory,
                                                                     monkeypatch):
  """Without a run directory (no checkpoints) train() dispatches each chunk and its
  evaluation before it logs the previous chunk; the tiny run checkpoints every chunk, so it
  logs each before the next starts. Same programs, same keys: the same metrics lines and
  eval returns, bitwise. And where the run's wall time went: every part, adding up to it.
  Here (train(compile_ahead=True)) the chunk and evaluation programs compile on a background
  thread while init compiles, for ShapeDtypeStructs of the state; the tiny run compiled
  them in turn on the main thread: the same programs."""
  run = tiny_run(tmp_path_factory)
  ahead, counts, _ = counting_train(TINY, monkeypatch, seeds=SEEDS, compile_ahead=True)
  assert dict(counts) == {"init": 1, "chunk": 1, "evaluate": 1}
  assert strip_time(ahead.metrics) == strip_time(run.result.metrics)
  np.testing.assert_array_equal(ahead.eval_returns, run.result.eval_returns)
  background = ahead.time["compile_ahead"]
  assert set(background) == {"chunk", "evaluate"} and min(background.values()) > 0
  assert "compile_ahead" not in run.result.time
  # The time breakdown (summary.json's, here TrainResult.time): parts >= 0 but "other".
  t = ahead.time
  parts = t["time_breakdown"]
  assert set(parts) == set(runlog.TIME_PARTS) | {"other"}
  assert abs(sum(parts.values()) - t["wall_seconds"]) < 1e-6
  assert all(v >= 0 for k, v in parts.items() if k != "other")
  assert parts["chunks"] > 0 and parts["evaluations"] > 0 and parts["compile_chunk"] > 0
  assert parts["checkpoints"] == 0 and parts["restore"] == 0 and parts["finish"] == 0
  assert 0 < t["seconds_to_first_chunk"] < t["wall_seconds"]
  assert [m["chunk_seconds"] > 0 and m["eval_seconds"] >= 0 for m in ahead.metrics] == [True] * 3
  assert parts["chunks"] == sum(m["chunk_seconds"] for m in ahead.metrics)
  assert not any("checkpoint_seconds" in m for m in ahead.metrics)


def test_a_compile_that_fails_in_the_background_raises_in_train(monkeypatch):
  """The chunk's compile runs on train()'s background thread; its error is train()'s, and
  the evaluation program after it is not compiled."""
  compile_lowered, compiled = tracecache.Program.compile_lowered, []

  def failing(self, lowered):
    compiled.append(self.name)
    if self.name == "chunk":
      raise RuntimeError("RESOURCE_EXHAUSTED: compiling the chunk")
    compile_lowered(self, lowered)
  monkeypatch.setattr(tracecache.Program, "compile_lowered", failing)
  with pytest.raises(RuntimeError, match="RESOURCE_EXHAUSTED: compiling the chunk"):
    train.train(TINY, seeds=SEEDS, compile_ahead=True)
  assert "chunk" in compiled and "evaluate" not in compiled


PROGRAMS = ("init", "chunk", "evaluate")


# The exported programs compile anew (another HLO than the plain programs'): ~50 s of the
# suite's CPU, so slow-marked; tests/test_tracecache.py checks the same on a small program.
@pytest.mark.slow
def test_a_second_run_reads_its_programs_from_the_trace_cache_and_traces_none(
    tmp_path_factory, monkeypatch):
  """train(trace_cache=DIR) twice: the first traces init, chunk and evaluate once each and
  writes them; the second reads all three, not one Python trace (the counters stay at
  zero); both are the plain run's, bitwise. A file that is unreadable is traced again (a
  warning names it) and rewritten; another config is another key."""
  from pathlib import Path
  run = tiny_run(tmp_path_factory)
  cache = str(tmp_path_factory.mktemp("trace_cache"))
  first, counts, _ = counting_train(TINY, monkeypatch, seeds=SEEDS, trace_cache=cache)
  assert dict(counts) == {"init": 1, "chunk": 1, "evaluate": 1}
  assert first.time["trace_cache"]["programs"] == dict.fromkeys(PROGRAMS, "traced")
  assert strip_time(first.metrics) == strip_time(run.result.metrics)
  again, counts, _ = counting_train(TINY, monkeypatch, seeds=SEEDS, trace_cache=cache)
  assert dict(counts) == {}
  note = again.time["trace_cache"]
  assert note["programs"] == dict.fromkeys(PROGRAMS, "read")
  assert strip_time(again.metrics) == strip_time(run.result.metrics)
  np.testing.assert_array_equal(again.eval_returns, run.result.eval_returns)
  assert again.time["time_breakdown"]["compile_chunk"] < run.result.time["time_breakdown"][
      "compile_chunk"]
  program = Path(note["directory"]) / "evaluate.program"
  program.write_bytes(b"not a program")
  with pytest.warns(UserWarning, match=f"{program} is unreadable"):
    third, counts, _ = counting_train(TINY, monkeypatch, seeds=SEEDS, trace_cache=cache)
  assert dict(counts) == {"evaluate": 1}
  assert third.time["trace_cache"]["programs"] == {"init": "read", "chunk": "read",
                                                   "evaluate": "traced"}
  np.testing.assert_array_equal(third.eval_returns, run.result.eval_returns)
  assert program.stat().st_size > 1000   # rewritten
  # Another config, another key (its programs are not those of this one).
  other = dataclasses.replace(TINY, seed=1)
  assert (tracecache.run_key(json.dumps(dataclasses.asdict(other), sort_keys=True), seeds=SEEDS,
                             factors=None, env_factors=None)
          != Path(note["directory"]).name)

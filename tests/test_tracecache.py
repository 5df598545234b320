"""swil_jax/tracecache.py on a small program: a second `Program` of the same store reads
the exported module instead of tracing (its Python body does not run), computes what
plain jit computes bitwise (pytrees in and out, weak types, a PRNG key, a donated first
argument), and any mismatch or damage is traced anew. The trainer's use (a resumed CLI run
reads all three programs and equals the uninterrupted run) is in tests/test_reliability.py
(test_sigkill_then_resume_reproduces_the_uninterrupted_run_bitwise)."""
import collections
import json
import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from swil_jax import tracecache


def _step(calls: collections.Counter):
  """A jitted (state, data) -> (state, metrics) with the shapes of a chunk: a dict state
  with a PRNG key, a weak-typed scalar in, a float metric out."""
  @jax.jit
  def step(state, data):
    calls["traces"] += 1   # runs once per trace, never in the compiled program
    key, sub = jax.random.split(state["key"])
    w = state["w"] + data["lr"] * jnp.tanh(data["x"] @ state["w"]).sum(0)[:, None] * 1e-2
    noise = jax.random.normal(sub, w.shape)
    return {"w": w + 1e-3 * noise, "key": key, "n": state["n"] + 1}, {"loss": jnp.mean(w ** 2)}
  return step


def _args():
  state = {"w": jnp.ones((4, 1)) * 0.5, "key": jax.random.key(3), "n": jnp.int32(0)}
  data = {"x": jnp.arange(12.0).reshape(3, 4) / 10, "lr": 0.1}   # lr: a weak-typed float
  return state, data


def _bits(tree):
  return [np.asarray(jax.random.key_data(x)) if jax.dtypes.issubdtype(x.dtype,
                                                                       jax.dtypes.prng_key)
          else np.asarray(x) for x in jax.tree.leaves(tree)]


def _run(program, n=3):
  state, data = _args()
  program.compile(state, data)
  out = []
  for _ in range(n):
    state, m = program(state, data)   # the state passed in is donated: keep its bits
    out.append(_bits((state, m)))
  return out


def _assert_bitwise(a, b):
  for x, y in zip(a, b, strict=True):
    assert x.dtype == y.dtype and np.array_equal(x, y)


def test_a_second_program_of_the_store_reads_it_traces_nothing_and_computes_the_same(tmp_path):
  plain_calls, calls = collections.Counter(), collections.Counter()
  plain = _run(tracecache.Program(_step(plain_calls), "step", None, donate_first=True))
  assert plain_calls["traces"] == 1
  store = tracecache.Store(str(tmp_path), "k" * 32)
  first = tracecache.Program(_step(calls), "step", store, donate_first=True)
  out_first = _run(first)
  assert first.hit is False and calls["traces"] == 1
  path = tmp_path / ("k" * 32) / "step.program"
  assert path.is_file() and oct(path.stat().st_mode & 0o777) == "0o644"
  second = tracecache.Program(_step(calls), "step", store, donate_first=True)
  out_second = _run(second)
  assert second.hit is True and calls["traces"] == 1   # read: the body never ran again
  for a, b, c in zip(plain, out_first, out_second):
    _assert_bitwise(a, b)
    _assert_bitwise(a, c)
  # out_info: what jit's own trace gives (shapes, dtypes, the key's dtype, the tree).
  state, data = _args()
  want = jax.eval_shape(_step(collections.Counter()), state, data)
  got = tracecache.Program(_step(calls), "step", store).out_info(state, data)
  assert jax.tree.structure(got) == jax.tree.structure(want)
  assert [(x.shape, x.dtype) for x in jax.tree.leaves(got)] == [
      (x.shape, x.dtype) for x in jax.tree.leaves(want)]
  # The first argument is donated: its buffers are gone after the call, as with jit.
  s, d = _args()
  second(s, d)
  assert s["w"].is_deleted()


def test_other_shapes_or_a_damaged_file_are_traced_anew(tmp_path):
  calls = collections.Counter()
  store = tracecache.Store(str(tmp_path), "key")
  _run(tracecache.Program(_step(calls), "step", store), n=1)
  assert calls["traces"] == 1
  # Other argument shapes: the stored program is not for them; traced and rewritten.
  state, data = _args()
  wide = {"x": jnp.ones((5, 4)), "lr": 0.1}
  p = tracecache.Program(_step(calls), "step", store)
  p(state, wide)
  assert p.hit is False and calls["traces"] == 2
  q = tracecache.Program(_step(calls), "step", store)
  q(state, wide)
  assert q.hit is True and calls["traces"] == 2
  # A damaged file: a warning naming it, traced again, and the file is whole once more.
  path = store.path("step")
  path.write_bytes(path.read_bytes()[:100])
  r = tracecache.Program(_step(calls), "step", store)
  with pytest.warns(UserWarning, match=f"{path} is unreadable"):
    r(state, wide)
  assert r.hit is False and calls["traces"] == 3
  assert tracecache.Program(_step(calls), "step", store).out_info(state, wide) is not None
  assert calls["traces"] == 3
  # A directory it cannot write to: a warning, and the run goes on with its program.
  blocked = tmp_path / "file"
  blocked.write_text("not a directory")
  s = tracecache.Program(_step(calls), "step", tracecache.Store(str(blocked), "key"))
  with pytest.warns(UserWarning, match="could not write"):
    _, m = s(state, data)
  assert np.isfinite(float(m["loss"]))


def test_the_run_key_changes_with_what_a_trace_reads(monkeypatch):
  cfg = json.dumps({"env": "hopper", "seed": 0})
  key = tracecache.run_key(cfg, seeds=2, factors=None, env_factors=None)
  assert key == tracecache.run_key(cfg, seeds=2, factors=None, env_factors=None)
  assert len(key) == 32
  others = [tracecache.run_key(json.dumps({"env": "hopper", "seed": 1}), seeds=2,
                               factors=None, env_factors=None),
            tracecache.run_key(cfg, seeds=3, factors=None, env_factors=None),
            tracecache.run_key(cfg, seeds=2, factors=(1.0, 0.0), env_factors=None),
            tracecache.run_key(cfg, seeds=2, factors=(1.0, 0.0), env_factors=(0.0, 1.0))]
  monkeypatch.setitem(os.environ, "XLA_FLAGS", os.environ.get("XLA_FLAGS", "") + " --x")
  others.append(tracecache.run_key(cfg, seeds=2, factors=None, env_factors=None))
  monkeypatch.undo()
  monkeypatch.setattr(tracecache, "_package_digest", lambda: "another package")
  others.append(tracecache.run_key(cfg, seeds=2, factors=None, env_factors=None))
  assert len({key, *others}) == len(others) + 1
  assert tracecache.can_export() is None   # flatbuffers is a dependency


def test_a_program_that_jax_export_refuses_runs_as_plain_jit(tmp_path, monkeypatch):
  """(seen possible: a custom call outside jax.export's allowlist) A warning, no file, the
  plain program's results, and `not_exported` for summary.json's note."""
  def refuse(*a, **k):
    raise ValueError("Cannot serialize code with custom calls whose targets have no "
                     "compatibility guarantees: some_kernel")
  calls = collections.Counter()
  plain = _run(tracecache.Program(_step(collections.Counter()), "step", None), n=2)
  monkeypatch.setattr(jax.export, "export", refuse)
  store = tracecache.Store(str(tmp_path), "key")
  p = tracecache.Program(_step(calls), "step", store, donate_first=True)
  with pytest.warns(UserWarning, match="the step program could not be exported .ValueError: "
                                       "Cannot serialize"):
    got = _run(p, n=2)
  assert p.store is None and p.hit is None and "some_kernel" in p.not_exported
  assert not store.path("step").exists() and calls["traces"] == 1
  for a, b in zip(plain, got):
    _assert_bitwise(a, b)

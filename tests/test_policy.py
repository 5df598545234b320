"""Tests for swil_jax.policy on a real (tiny) run directory made by the trainer.

This process's tiny run (`tiny_run`) trains 2 seeds of plain SAC on positional
inverted_pendulum with tiny networks (conftest.TINY_SAC; compile dominates: about a minute
of CPU) once per process: test_render renders its run directory and test_trace_count
checks the trace counts and the compiled pipeline of the same run, when they run in the
same pytest process (conftest.XDIST_GROUPS puts the three files on one xdist worker).
"""
import collections
import dataclasses
import functools
import json
import shutil
from typing import Any, NamedTuple

import jax
import numpy as np
import pytest
from brax.envs.wrappers import training as brax_training

from swil_jax import policy
from swil_jax import rollout
from swil_jax import sac
from swil_jax import algorithms
from swil_jax import pipeline
from swil_jax import sharding
from swil_jax import train
from conftest import TINY_SAC

TINY = TINY_SAC   # 3 chunks of 32 env steps; the programs of test_trace_count.py
SEEDS = 2
RUN_NAME = "tiny_sac_run"


def counting(p: pipeline.Pipeline, counts: collections.Counter) -> pipeline.Pipeline:
  """p with init, chunk and evaluate counting their traces into `counts`."""
  def wrap(name, f):
    @functools.wraps(f)   # the same name: jit's program (and its persistent-cache key) is f's
    def counted(*args):
      counts[name] += 1   # runs once per trace, never in the compiled program
      return f(*args)
    return counted
  return p._replace(init=wrap("init", p.init), chunk=wrap("chunk", p.chunk),
                    evaluate=wrap("evaluate", p.evaluate))


class TinyRun(NamedTuple):
  """This process's tiny run: its directory, what train() returned, the traces of the
  pipeline's functions during train() (test_trace_count.py) and the compiled pipeline
  train() ran (jit(vmap(.)) of the counting functions: later traces count on)."""
  path: Any
  result: train.TrainResult
  traces: dict
  counts: collections.Counter
  pipe: pipeline.Pipeline


_TINY_RUN = []   # the process's TinyRun, once trained


def counting_train(cfg, monkeypatch, **kw):
  """train.train(cfg, **kw) with its pipeline's functions counting their traces:
  (TrainResult, the Counter, the compiled pipeline)."""
  counts, compiled = collections.Counter(), []
  # What train() builds with: the learner of cfg's row of the algorithm table.
  row = algorithms.TABLE[cfg.algo]
  counted = lambda *a, **k: counting(row.learner.build(*a, **k), counts)
  monkeypatch.setitem(algorithms.TABLE, cfg.algo, dataclasses.replace(
      row, learner=dataclasses.replace(row.learner, build=counted)))
  compile_pipeline = sharding.compile_pipeline
  monkeypatch.setattr(sharding, "compile_pipeline",
                      lambda *a, **k: compiled.append(compile_pipeline(*a, **k)) or compiled[-1])
  result = train.train(cfg, **kw)
  assert len(compiled) == 1
  return result, counts, compiled[0]


def tiny_run(tmp_path_factory) -> TinyRun:
  """This process's tiny run (TINY, SEEDS seeds, a run directory), trained on first use."""
  if not _TINY_RUN:
    path = tmp_path_factory.getbasetemp() / RUN_NAME
    with pytest.MonkeyPatch.context() as mp:
      result, counts, pipe = counting_train(TINY, mp, seeds=SEEDS, out_dir=str(path))
    _TINY_RUN.append(TinyRun(path, result, dict(counts), counts, pipe))
  return _TINY_RUN[0]


def tiny_run_dir(tmp_path_factory):
  """This process's tiny run directory."""
  return tiny_run(tmp_path_factory).path


@pytest.fixture(scope="module")
def run(tmp_path_factory):
  r = tiny_run(tmp_path_factory)
  return r.path, r.result


def _seed_state(result, i):
  return jax.tree.map(lambda x: x[i], result.state.sac)


def _obs_batch(num=5):
  # Observations of inverted_pendulum: [cart x, pole angle, cart v, pole w].
  return np.random.default_rng(0).normal(size=(num, 4)).astype(np.float32)


@pytest.mark.parametrize("seed_index", [0, 1])
def test_actions_equal_sac_act_on_final_params(run, seed_index):
  path, result = run
  act, env = policy.load_policy(path, seed_index=seed_index)
  nets = sac.make_networks(4, 1, TINY.sac)
  state = _seed_state(result, seed_index)
  reference = jax.jit(lambda s, o: sac.act(nets, s, o, None, deterministic=True))
  obs = _obs_batch()
  got = np.asarray(act(obs))
  assert got.shape == (5, 1) and got.dtype == np.float32
  np.testing.assert_array_equal(got, np.asarray(reference(state, obs)))
  got_one = np.asarray(act(obs[0]))
  assert got_one.shape == (1,)
  np.testing.assert_array_equal(got_one, np.asarray(reference(state, obs[0])))
  # Eager (op-by-op) sac.act agrees to float rounding.
  np.testing.assert_allclose(got, np.asarray(sac.act(nets, state, obs, None, deterministic=True)),
                             rtol=1e-6, atol=1e-7)
  # And it is tanh of the policy mean: inside (-1, 1).
  assert np.all(np.abs(got) < 1)


def test_seeds_have_their_own_params(run):
  path, _ = run
  act0, _ = policy.load_policy(path, seed_index=0, with_env=False)
  act1, _ = policy.load_policy(path, seed_index=1, with_env=False)
  obs = _obs_batch()
  assert not np.array_equal(np.asarray(act0(obs)), np.asarray(act1(obs)))


def test_restored_tree_equals_train_result(run):
  path, result = run
  params, info = policy.restore_policy_params(path)
  assert info.seeds == SEEDS and info.obs_size == 4 and info.action_size == 1
  assert info.env == TINY.env and info.sac == TINY.sac
  want = {"policy": result.state.sac.policy_params, "normalizer": result.state.sac.normalizer}
  jax.tree.map(lambda a, b: np.testing.assert_array_equal(np.asarray(a), np.asarray(b)),
               params, want)


def test_env_is_base_or_wrapped(run):
  path, _ = run
  act, env = policy.load_policy(path)
  assert not isinstance(env, (rollout.TrainingWrapper, brax_training.VmapWrapper))
  assert env is env.unwrapped and env.action_size == 1
  state = jax.jit(env.reset)(jax.random.key(0))
  assert state.obs.shape == (4,)
  action = act(state.obs)
  assert action.shape == (1,)
  env.step(state, action)  # the base env takes the policy's action as is
  _, wrapped = policy.load_policy(path, wrapped=True)
  assert isinstance(wrapped, rollout.TrainingWrapper)
  assert wrapped.episode_length == 20 and wrapped.action_repeat == 1
  _, none = policy.load_policy(path, with_env=False)
  assert none is None


def test_bad_obs_shape(run):
  act, _ = policy.load_policy(run[0], with_env=False)
  with pytest.raises(ValueError, match=r"obs must be \[4\] or \[N, 4\], got \[3\]"):
    act(np.zeros(3, np.float32))
  with pytest.raises(ValueError, match=r"got \[2, 2, 4\]"):
    act(np.zeros((2, 2, 4), np.float32))


def test_bad_seed_index(run):
  for bad in (2, -1, 0.0, True):
    with pytest.raises(policy.PolicyLoadError, match=r"seed_index must be an int in \[0, 2\)"):
      policy.load_policy(run[0], seed_index=bad, with_env=False)


def test_missing_and_unfinished_run_dirs(tmp_path, run):
  with pytest.raises(policy.PolicyLoadError, match="no such run directory"):
    policy.load_policy(tmp_path / "nope")
  (tmp_path / "empty").mkdir()
  with pytest.raises(policy.PolicyLoadError, match="not a run directory"):
    policy.load_policy(tmp_path / "empty")
  # A run killed before the end: config.json and checkpoints, no policy.
  unfinished = tmp_path / "unfinished"
  shutil.copytree(run[0], unfinished)
  shutil.rmtree(unfinished / "policy")
  (unfinished / "policy.json").unlink()
  with pytest.raises(policy.PolicyLoadError,
                     match=r"has not finished: policy.json, policy/ missing.*checkpoints "
                           r"\['\d+'.*--resume"):
    policy.load_policy(unfinished)


def test_malformed_policy_json(tmp_path, run):
  bad = tmp_path / "bad"
  shutil.copytree(run[0], bad)
  info = json.loads((bad / "policy.json").read_text())
  (bad / "policy.json").write_text(json.dumps({k: v for k, v in info.items() if k != "sac"}))
  with pytest.raises(policy.PolicyLoadError, match=r"missing key\(s\) \['sac'\]"):
    policy.load_policy(bad)
  (bad / "policy.json").write_text(json.dumps(dict(info, seeds=0)))
  with pytest.raises(policy.PolicyLoadError, match="'seeds' must be a positive integer"):
    policy.load_policy(bad)
  (bad / "policy.json").write_text(json.dumps(dict(info, sac=dict(info["sac"], width=3))))
  with pytest.raises(policy.PolicyLoadError, match=r"unknown key\(s\) \['width'\]"):
    policy.load_policy(bad)
  (bad / "policy.json").write_text("{not json")
  with pytest.raises(policy.PolicyLoadError, match="not JSON"):
    policy.load_policy(bad)


def test_unreadable_checkpoint(tmp_path, run):
  # policy.json claims other network sizes than the checkpoint holds.
  other = tmp_path / "other"
  shutil.copytree(run[0], other)
  info = json.loads((other / "policy.json").read_text())
  info["sac"]["policy_hidden"] = [16, 16]
  (other / "policy.json").write_text(json.dumps(info))
  with pytest.raises(policy.PolicyLoadError, match=r"cannot restore.*policy_hidden \[16, 16\]"):
    policy.load_policy(other, with_env=False)
  # Data files of the checkpoint deleted (a truncated copy).
  cut = tmp_path / "cut"
  shutil.copytree(run[0], cut)
  for f in (cut / "policy").rglob("*"):
    if f.is_file() and f.parent.name == "d":
      f.unlink()
  with pytest.raises(policy.PolicyLoadError, match="cannot restore"):
    policy.load_policy(cut, with_env=False)

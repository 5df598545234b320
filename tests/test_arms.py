"""Reward-factor arms in one program: train(cfg, seeds=S, reward_factors=F).

Every algorithm's reward is shaped in one place (rewards/shaping.py): the learner sees
F x (reward.scale x r + reward.offset) + G x r_env, checked against each reward factory's
own r; the traced arm factor F gives exactly the reward of `config.with_reward_factor`'s
config (SWIL: every reward form, absorbing on/off, relabel on/off, atom replacement
on/off); run a * S + j of an arms program is seed j of a separate
`train(with_reward_factor(cfg, F[a]), seeds=S)`; bad factors are refused before anything
is built. The train() tests share one 4-arm x 2-seed run (`arms_run`).
"""
import dataclasses
import itertools
import json
import shutil

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from swil_jax import config, train
from swil_jax.config import ConfigError, DiscConfig, RewardConfig, TrainConfig
from swil_jax import algorithms
from swil_jax.rewards.interface import PolicyContext
from tests.test_swil_options import make_transitions
from conftest import GOAL_ENV, run_cli
from tests.test_train import strip_time, tiny

O, A = 3, 2
CTX = PolicyContext()


def _goal(demos: str, **reward_kw) -> TrainConfig:
  """The runs' config: test_train's tiny SWIL on point_goal (swil_jax/probe.py, pure
  jax.numpy: its programs compile in a fifth of inverted_pendulum's time) for 456 env steps,
  2 chunks of 100 after a 256-step prefill, with 16x16 actor, critics and projection net
  (the arms plumbing checked here does not depend on the widths: at 256x256 running the
  updates takes most of a warm run's time); `reward_kw` replaces reward fields."""
  cfg = tiny(demos, env=GOAL_ENV, total_steps=456, log_every=100, eval_every=100,
             checkpoint_every=100)
  return dataclasses.replace(
      cfg, sac=dataclasses.replace(cfg.sac, policy_hidden=(16, 16), q_hidden=(16, 16)),
      disc=dataclasses.replace(cfg.disc, hidden=(16, 16)),
      reward=dataclasses.replace(cfg.reward, **reward_kw))


def _states(cfg):
  """SWIL of cfg after one update, and its reward object."""
  imit = algorithms.make_reward("swil", cfg, O, A)
  state = imit.init(jax.random.key(0), make_transitions(jax.random.key(1), 32))
  state, _ = imit.update(state, make_transitions(jax.random.key(2), 32, 3),
                         make_transitions(jax.random.key(3), 32), jax.random.key(4), CTX)
  return imit, state


@pytest.mark.parametrize("form,absorbing,relabel,replace", [
    *((f, a, False, False) for f, a in itertools.product(
        ("replacement", "transport", "potential"), (False, True))),
    # atom replacement: observe's online reward (relabel False) or the env's (True)
    *((f, True, r, True) for f, r in itertools.product(("replacement", "potential"),
                                                       (False, True))),
    ("transport", False, True, False)])
def test_arm_factor_is_with_reward_factor(form, absorbing, relabel, replace):
  cfg = TrainConfig(disc=DiscConfig(num_slices=4, batch_size=32),
                    reward=RewardConfig(num_atoms=32, form=form, absorbing=absorbing,
                                        relabel=relabel, replace_atoms=replace,
                                        scale=1.7, offset=0.3))
  imit, state = _states(cfg)
  assert float(state.factor) == 1.0
  batch = make_transitions(jax.random.key(7), 12, term_every=4)
  fresh = make_transitions(jax.random.key(8), 8, term_every=3)
  factors = (1.0, 0.0, -1.0, 0.37)
  configured = [algorithms.make_reward("swil", config.with_reward_factor(cfg, f), O, A)
                for f in factors]

  @jax.jit   # one program for every factor (a compile per factor would be most of this test's time)
  def rewards(state, factored):
    """(reward, observe) of the traced factors' states and of each factor's config."""
    got = [(imit.reward(s, batch, CTX), imit.observe(s, fresh, CTX)) for s in factored]
    want = [(i.reward(state, batch, CTX), i.observe(state, fresh, CTX)) for i in configured]
    return got, want
  got, want = rewards(state, [imit.set_reward_factor(state, f) for f in factors + (-2.0,)])
  for f, (got_r, (got_s, got_o)), (want_r, (want_s, want_o)) in zip(factors, got, want):
    check = (np.testing.assert_array_equal if f in (1.0, 0.0, -1.0) else
             lambda a, b: np.testing.assert_allclose(a, b, rtol=1e-6, atol=1e-7))
    check(got_r, want_r)
    check(got_o, want_o)
    jax.tree.map(np.testing.assert_array_equal, got_s.reward.cache, want_s.reward.cache)
    assert np.any(np.asarray(want_r) != 0) or f == 0.0
  # the factor really multiplies (not a no-op), the tail included
  np.testing.assert_allclose(got[4][0], -2.0 * np.asarray(got[0][0]), rtol=1e-6)


@pytest.mark.parametrize("factors,message", [
    ((), "at least one factor"),
    ((1.0, float("nan")), "finite"),
    ((1.0, float("inf")), "finite"),
    ((True,), "finite real numbers"),
    (("1",), "finite real numbers"),
    ("1,0", "sequence of numbers"),
])
def test_bad_reward_factors_are_refused(goal_demos, factors, message):
  with pytest.raises(ConfigError, match=message):
    train.train(_goal(goal_demos), reward_factors=factors)


ARMS_ALGOS = "swil, sac, gail, gail-sn, dac, airl, pwil"   # the off-policy learner's


@pytest.mark.parametrize("algo", ["gail-ppo", "bc"])
def test_reward_factors_need_the_offpolicy_learner(goal_demos, algo):
  cfg = dataclasses.replace(_goal(goal_demos), algo=algo)
  with pytest.raises(ConfigError, match=f"algo must be one of {ARMS_ALGOS}, got '{algo}'"):
    train.validate(cfg, reward_factors=(1.0, -1.0))
  with pytest.raises(ConfigError, match="algo must be one of"):
    train.train(cfg, reward_factors=(1.0,))   # before the env or any program is built
  for other in ("sac", "dac"):   # any reward on the off-policy learner takes arms
    train.validate(dataclasses.replace(cfg, algo=other), reward_factors=(1.0, -1.0))


# One config per reward factory, each with a nonzero reward on random transitions.
SHAPED_ALGOS = ("swil", "sac", "gail", "gail-sn", "dac", "airl", "pwil", "gail-ppo")


@pytest.mark.parametrize("algo", SHAPED_ALGOS)
def test_every_reward_is_scaled_offset_and_factored_in_one_place(algo):
  """make's reward = F (scale r + offset) + G r_env of the factory's own reward r, for
  relabelled batches (`reward`) or the stored reward (`observe`, relabel off); defaults
  (1, 0, F = 1, G = 0) give r bit for bit."""
  scale, offset = 1.7, 0.3
  cfg = TrainConfig(algo=algo, num_envs=12, disc=DiscConfig(num_slices=4, batch_size=32),
                    reward=RewardConfig(num_atoms=32, scale=scale, offset=offset))
  plain_cfg = dataclasses.replace(cfg, reward=RewardConfig(num_atoms=32))
  shaped = algorithms.make_reward(algo, cfg, O, A)
  plain = algorithms.make_reward(algo, plain_cfg, O, A)
  factory = algorithms.algorithm(algo).reward(cfg, O, A)
  ctx = PolicyContext(log_prob=lambda o, a: -jnp.sum(jnp.square(a), axis=-1))   # AIRL's
  expert = make_transitions(jax.random.key(1), 32)
  state = shaped.init(jax.random.key(0), expert)
  if factory.uses_updates:
    state, _ = shaped.update(state, make_transitions(jax.random.key(2), 32, 3), expert,
                             jax.random.key(4), ctx)
  t = make_transitions(jax.random.key(7), 12, term_every=4)
  t = t._replace(reward=jnp.linspace(-1.0, 2.0, 12))   # an env reward that varies

  def seen(imit, s):   # what the learner trains on
    return imit.reward(s, t, ctx) if imit.relabel else imit.observe(s, t, ctx)[1]
  r = np.asarray(seen(factory, state.reward))
  assert np.std(r) > 0 or algo == "sac", r
  np.testing.assert_array_equal(seen(plain, state), r)
  np.testing.assert_allclose(seen(shaped, state), scale * r + offset, rtol=1e-6, atol=1e-6)
  for f, g in ((0.0, 0.0), (-1.0, 0.0), (0.37, 0.0), (0.0, 1.0), (-2.0, 0.5)):
    np.testing.assert_allclose(seen(shaped, shaped.set_reward_factor(state, f, g)),
                               f * (scale * r + offset) + g * np.asarray(t.reward),
                               rtol=1e-6, atol=1e-6, err_msg=f"{f}, {g}")
  if shaped.relabel:   # observe stores the env reward: the batch is relabelled later
    np.testing.assert_array_equal(shaped.observe(state, t, ctx)[1], t.reward)


@pytest.mark.parametrize("relabel,replace", [(False, False), (True, False), (False, True),
                                             (True, True)])
def test_env_factor_adds_the_env_reward(relabel, replace):
  """set_reward_factor(state, f, g): f x the SWIL reward + g x the env reward (t.reward);
  g = 0 is the plain factor bit for bit, and (0, 1) is exactly the env reward: the
  reference arm "SAC on the env reward" of a learning check."""
  cfg = TrainConfig(disc=DiscConfig(num_slices=4, batch_size=32),
                    reward=RewardConfig(num_atoms=32, relabel=relabel, replace_atoms=replace,
                                        scale=1.7, offset=0.3))
  imit, state = _states(cfg)
  assert float(state.env_factor) == 0.0
  batch = make_transitions(jax.random.key(7), 12, term_every=4)
  fresh = make_transitions(jax.random.key(8), 8, term_every=3)
  reward = jax.jit(lambda s: imit.reward(s, batch, CTX))
  observe = jax.jit(lambda s: imit.observe(s, fresh, CTX)[1])
  for f in (1.0, -1.0, 0.37):
    np.testing.assert_array_equal(reward(imit.set_reward_factor(state, f, 0.0)),
                                  reward(imit.set_reward_factor(state, f)))
  env_only = imit.set_reward_factor(state, 0.0, 1.0)
  np.testing.assert_array_equal(reward(env_only), batch.reward)
  # what observe stores is the env's own reward (relabel or not: with relabel the buffer
  # holds the env reward and batches are relabelled by `reward`, checked above)
  np.testing.assert_array_equal(observe(env_only), fresh.reward)
  both = imit.set_reward_factor(state, 1.0, 0.5)
  np.testing.assert_allclose(reward(both), np.asarray(reward(state)) + 0.5 * np.asarray(
      batch.reward), rtol=1e-6, atol=1e-6)
  assert np.any(np.asarray(batch.reward) != 0)


@pytest.mark.parametrize("factors,env,message", [
    (None, (1.0,), "needs reward_factors"),
    ((1.0, 0.0), (1.0,), "has 1 factors, reward_factors 2"),
    ((1.0,), (float("nan"),), "env_reward_factors must be finite"),
    ((1.0,), (), "env_reward_factors must hold at least one"),
])
def test_bad_env_reward_factors_are_refused(goal_demos, factors, env, message):
  with pytest.raises(ConfigError, match=message):
    train.train(_goal(goal_demos), reward_factors=factors, env_reward_factors=env)


def _resumed_from(run_dir) -> list[int]:
  """The chunks that the resumes of a run directory restored (its events.jsonl)."""
  events = [json.loads(s) for s in (run_dir / "events.jsonl").read_text().splitlines()]
  return [e["resumed_from_chunk"] for e in events if e.get("resumed")]


CONTROLS = "zero,flipped,sac"


@pytest.fixture(scope="module")
def arms_run(goal_demos, tmp_path_factory):
  """The `--controls zero,flipped,sac` program (arms swil, reward zeroed, sign-flipped, SAC
  on the env reward: factors (1, 0, -1, 0), env factors (0, 0, 0, 1)) x 2 seeds of `_goal`
  with the reward stored at collection (relabel off) and offset 0.1, trained by train()
  into run directory `full`, and the same run cut after its first chunk into `part` (each
  test resumes its own copy). One program for the three tests below: the CLI run of the
  third compiles nothing new. Returns (cfg, train()'s arms keywords, the full run's
  TrainResult, full, part)."""
  cfg = _goal(goal_demos, relabel=False, offset=0.1)
  factors, env = config.control_arms(CONTROLS)
  kw = dict(seeds=2, reward_factors=factors, env_reward_factors=env)
  root = tmp_path_factory.mktemp("arms")
  full = train.train(cfg, out_dir=str(root / "full"), **kw)
  train.train(cfg, out_dir=str(root / "part"), stop_after_chunks=1, **kw)
  return cfg, kw, full, root / "full", root / "part"


def test_arms_program_equals_separate_runs_and_resumes(arms_run, tmp_path):
  """4 arms x 2 seeds in one program (run a * 2 + j: arm a, seed j of a sweep from seed 0).
  Run 5 (arm -1.0, seed 1) is the config with its reward flipped by `with_reward_factor`
  and seed 1, run alone: one comparison that a wrong seed (keys of another run) or a wrong
  arm (factor) would fail. The reward is stored at collection (relabel off), so the factor
  must already be in place for the prefill inside init; the offset is flipped with the
  scale. A run cut after its first chunk resumes bitwise, with its factors."""
  cfg, kw, arms, full_dir, part_dir = arms_run
  assert arms.eval_returns.shape == (8, 4)
  keys = ("q_loss", "policy_loss", "reward_mean", "disc_loss", "alpha", "q_mean")
  assert len(arms.metrics) == 2
  for m in arms.metrics:
    for k, v in m.items():
      assert np.all(np.isfinite(v)), k
    for k in keys:
      assert len(m[k + "_per_seed"]) == 8, k
  last = arms.metrics[-1]
  # The two seeds of an arm really differ (~15% in q_loss).
  for a in range(4):
    assert last["q_loss_per_seed"][2 * a] != last["q_loss_per_seed"][2 * a + 1]
  alone = train.train(config.with_reward_factor(dataclasses.replace(cfg, seed=1), -1.0), seeds=1)
  assert len(alone.metrics) == 2
  # Float32, vmapped over 8 runs vs run alone: other rounding only. Measured at these 16x16
  # widths: metrics agree to 7e-8 relative, eval returns to 2.2e-6 relative, params to
  # 2.7e-6 absolute; another seed's or arm's figures differ by percents.
  for ma, ms in zip(arms.metrics, alone.metrics):
    for k in keys:
      np.testing.assert_allclose(ma[k + "_per_seed"][5], ms[k + "_per_seed"][0], rtol=1e-5,
                                 atol=1e-7, err_msg=k)
    np.testing.assert_allclose(ma["eval_return_per_seed"][5], ms["eval_return_per_seed"][0],
                               rtol=1e-4)
  np.testing.assert_allclose(arms.eval_returns[5], alone.eval_returns[0], rtol=1e-4)
  pa = jax.tree.map(lambda x: np.asarray(x[5]), arms.policy_params)
  ps = jax.tree.map(lambda x: np.asarray(x[0]), alone.policy_params)
  jax.tree.map(lambda a, b: np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-4), pa, ps)
  # the arms really differ: opposite rewards from the same seed, none from the zeroed arm
  assert np.sign(last["reward_mean_per_seed"][0]) == -np.sign(last["reward_mean_per_seed"][4])
  assert last["reward_mean_per_seed"][2:4] == [0.0, 0.0]
  # recorded; a resumed arms run equals the uninterrupted one
  stored = json.loads((full_dir / "config.json").read_text())
  assert stored["seeds"] == 2 and stored["reward_factors"] == [1.0, 0.0, -1.0, 0.0]
  summary = json.loads((full_dir / "summary.json").read_text())
  assert summary["reward_factors"] == [1.0, 0.0, -1.0, 0.0]
  assert len(summary["eval_return_mean_per_seed"]) == 8
  assert json.loads((full_dir / "policy.json").read_text())["seeds"] == 8
  part = tmp_path / "part"
  shutil.copytree(part_dir, part)
  with pytest.raises(ConfigError, match="reward_factors: stored"):
    train.train(cfg, out_dir=str(part), resume=True,
                **dict(kw, reward_factors=(1.0, 0.0, 1.0, 0.0)))
  resumed = train.train(cfg, out_dir=str(part), resume=True, **kw)
  assert _resumed_from(part) == [1]   # restored chunk 1, not started over
  assert strip_time(resumed.metrics) == strip_time(arms.metrics)
  np.testing.assert_array_equal(resumed.eval_returns, arms.eval_returns)
  np.testing.assert_array_equal(np.asarray(resumed.state.replay.data.reward),
                                np.asarray(arms.state.replay.data.reward))
  np.testing.assert_array_equal(jnp.asarray(resumed.state.imitation.factor),
                                [1, 1, 0, 0, -1, -1, 0, 0])
  np.testing.assert_array_equal(jnp.asarray(resumed.state.imitation.env_factor),
                                [0.0] * 6 + [1.0] * 2)


def test_env_reward_arm_stores_the_env_reward_and_is_recorded(arms_run):
  """The reference arm (SWIL reward x 0 + env reward x 1, runs 6 and 7) beside the SWIL
  arm (runs 0 and 1): its stored rewards are the env's (the reward statistics of the arm
  are those of the env reward logged while training), and the factors are recorded. (A
  resume restores them: test_arms_program_equals_separate_runs_and_resumes.)"""
  _, _, full, full_dir, _ = arms_run
  np.testing.assert_array_equal(jnp.asarray(full.state.imitation.env_factor),
                                [0.0] * 6 + [1.0] * 2)
  # runs 6, 7 store the env reward: their replay rewards are their training env rewards
  data = full.state.replay.data
  from swil_jax import probe
  for run in (6, 7):
    size = int(np.asarray(full.state.replay.size)[run])
    next_x = np.asarray(data.next_observation[run, :size, 0])
    np.testing.assert_allclose(np.asarray(data.reward[run, :size]),
                               np.exp(-np.square((next_x - probe.TARGET) / probe.WIDTH)),
                               rtol=1e-5, atol=1e-6)   # point_goal's env reward of x'
    assert np.std(np.asarray(data.reward[run, :size])) > 0
  last = full.metrics[-1]
  assert last["reward_mean_per_seed"][6] != last["reward_mean_per_seed"][0]
  # the fraction of SAC's batch rewards > 0: none for the zeroed arm (runs 2, 3: reward 0),
  # all for the env-reward arm (point_goal's reward exp(-d^2) > 0 near the rail's range)
  pos = last["reward_pos_frac_per_seed"]
  assert pos[2:4] == [0.0, 0.0], pos
  assert all(0.0 <= p <= 1.0 for p in pos) and min(pos[6:8]) > 0.5, pos
  # the stored reward's across-env correlation with the env reward: 1 for the arm that
  # stores the env reward; the SWIL arm's is some other value in [-1, 1]
  corr = last["reward_env_corr_per_seed"]
  np.testing.assert_allclose(corr[6:8], 1.0, rtol=1e-4)
  assert all(-1.0 <= c < 0.99 for c in corr[0:2]), corr
  stored = json.loads((full_dir / "config.json").read_text())
  assert stored["env_reward_factors"] == [0.0, 0.0, 0.0, 1.0]
  summary = json.loads((full_dir / "summary.json").read_text())
  assert summary["env_reward_factors"] == [0.0, 0.0, 0.0, 1.0]


def test_controls_flag_runs_the_arms_and_resume_keeps_them(arms_run, tmp_path, capsys):
  """`--controls zero,flipped,sac` on the probe env: one program of 4 arms (swil, reward
  zeroed, sign-flipped, SAC on the env reward), the run of train(reward_factors=...,
  env_reward_factors=...) (the same metrics), recorded in config.json; summary.json, the
  printed summary and swil_jax.plot split every per-seed figure by arm; --resume of a cut
  run continues it with its arms (metrics equal to the uninterrupted run's)."""
  from swil_jax import plot
  cfg, kw, _, train_dir, part_dir = arms_run
  cfg_file = tmp_path / "probe.json"
  cfg_file.write_text(json.dumps(dataclasses.asdict(cfg)))
  full = tmp_path / "full"
  code, out, err = run_cli(capsys, "--config", cfg_file, "--controls", CONTROLS,
                        "--seeds", 2, "--out", full, "--no-progress")
  assert code == 0, err[-2000:]
  lines = lambda d: [json.loads(x) for x in (d / "metrics.jsonl").read_text().splitlines()]
  assert len(lines(full)) == 2 and strip_time(lines(full)) == strip_time(lines(train_dir))
  stored = json.loads((full / "config.json").read_text())
  assert (stored["seeds"], stored["reward_factors"], stored["env_reward_factors"]) == (
      2, [1.0, 0.0, -1.0, 0.0], [0.0, 0.0, 0.0, 1.0])
  summary = json.loads((full / "summary.json").read_text())
  norm = summary["normalized_return_per_seed"]
  assert len(norm) == 8 and len(set(norm)) > 1
  assert list(summary["arms"]) == ["swil", "zero", "flipped", "sac"]
  for a, name in enumerate(summary["arms"]):
    assert summary["arms"][name]["normalized_return_per_seed"] == norm[2 * a:2 * a + 2]
  printed = json.loads(out.strip().splitlines()[-1])
  assert printed["arms"]["sac"]["normalized_return_per_seed"] == norm[6:8]
  # the plot draws one curve per arm, each of its own two rows of the metrics
  steps, returns = plot.read_curve(full, normalized=True)
  curves, labels = plot.split_by_arm([full], [(steps, returns)], plot.run_labels([full]))
  assert [lab.split(": ")[-1] for lab in labels] == [
      "SWIL", "reward zeroed", "sign-flipped", "SAC on the env reward"]
  for a, (_, r) in enumerate(curves):
    np.testing.assert_array_equal(r, returns[:, 2 * a:2 * a + 2])
  assert plot.plot_runs([full], tmp_path / "arms.png").stat().st_size > 0
  # a cut run resumes with its arms; --controls with --resume is refused (stored ones rule)
  part = tmp_path / "part"
  shutil.copytree(part_dir, part)
  code, _, err = run_cli(capsys, "--resume", "--out", part, "--controls")
  assert code == 2 and "drop --controls" in err
  with pytest.raises(ConfigError, match="env_reward_factors: stored"):
    train.train(cfg, out_dir=str(part), resume=True, seeds=2,
                reward_factors=kw["reward_factors"])
  code, _, err = run_cli(capsys, "--resume", "--out", part, "--no-progress")
  assert code == 0, err[-2000:]
  assert _resumed_from(part) == [1]
  assert strip_time(lines(part)) == strip_time(lines(full))
  assert json.loads((part / "summary.json").read_text())["arms"] == summary["arms"]


@pytest.mark.parametrize("spec, message", [
    ("swil", "unknown arm 'swil'"), ("zero,zeros", "unknown arm 'zeros'"),
    ("zero,zero", "an arm is named twice"), (",", "unknown arm ','")])
def test_bad_controls_are_refused_before_anything_runs(spec, message, capsys, tmp_path):
  code, _, err = run_cli(capsys, "--env", "inverted_pendulum", "--controls", spec,
                      "--out", tmp_path / "never")
  assert code == 2 and message in err
  assert not (tmp_path / "never").exists()

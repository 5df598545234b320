"""Tests for swil_jax.rollout on Brax's positional hopper (CPU, small)."""
import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from swil_jax import config
from swil_jax import rollout
from tests.conftest import GOAL_ENV

# Hopper with action -1 on every actuator falls (z < 0.7) on its 8th step;
# with action 0 it stays healthy for > 200 steps (checked by hand).
FALL_STEP = 8
EPISODE_LENGTH = 10
NUM_ENVS = 2


@pytest.fixture(scope='module')
def env():
  return rollout.make_env(config.EnvConfig(
      name='hopper', backend='positional', episode_length=EPISODE_LENGTH))


@pytest.fixture(scope='module')
def base_step(env):
  return jax.jit(env.unwrapped.step)


@pytest.fixture(scope='module')
def base_reset(env):
  return jax.jit(env.unwrapped.reset)


def _slice(tree, i):
  return jax.tree.map(lambda x: x[i], tree)


def test_make_env_rejects_bad_names():
  with pytest.raises(ValueError, match="'hopperr'.*hopper"):
    rollout.make_env(config.EnvConfig(name='hopperr', backend='positional'))
  with pytest.raises(ValueError, match="'brax'.*positional"):
    rollout.make_env(config.EnvConfig(name='hopper', backend='brax'))
  with pytest.raises(ValueError, match='episode_length'):
    rollout.make_env(config.EnvConfig(name='hopper', backend='positional',
                                      episode_length=0))


def test_sizes(env):
  assert rollout.obs_size(env) == 11
  assert rollout.action_size(env) == 3


def _avals(tree):
  return jax.tree.map(lambda x: (x.shape, x.dtype, x.weak_type),
                      jax.eval_shape(lambda t: t, tree))


@pytest.fixture(scope='module')
def trajectory(env):
  """8 steps of action -1 (fall at step 8), then 12 of action 0, one jitted
  `rollout.step` call after another (the states of every step are kept).

  The second episode starts after the fall and hits the time limit of 10 at
  overall step 18; step 19 and 20 belong to a third episode.
  Returns (state0, actions, transitions [20, E], states [20, E], the number of
  traces of the jitted step, the 20 states as a list).
  """
  actions = jnp.concatenate([
      -jnp.ones((FALL_STEP, NUM_ENVS, 3)),
      jnp.zeros((12, NUM_ENVS, 3))])
  state0 = rollout.reset(env, jax.random.key(3), NUM_ENVS)
  traces = []

  def counted_step(state, action):
    traces.append(1)
    return rollout.step(env, state, action)

  step = jax.jit(counted_step)
  state, trs, states = state0, [], []
  for action in actions:
    state, tr = step(state, action)
    trs.append(tr)
    states.append(state)
  stack = lambda xs: jax.tree.map(lambda *x: jnp.stack(x), *xs)
  return state0, actions, stack(trs), stack(states), len(traces), states


def test_step_keeps_state_types(trajectory):
  """reset and step give identical shapes, dtypes and weak types, so the 20
  steps (a fall, an auto-reset, a time limit) ran on a single trace."""
  state0, _, tr, _, num_traces, states = trajectory
  assert num_traces == 1
  for s in states:
    assert jax.tree.structure(s) == jax.tree.structure(state0)
    assert _avals(s) == _avals(state0)
  assert tr.next_observation.shape == (20, NUM_ENVS, 11)
  assert tr.termination.shape == (20, NUM_ENVS)


def test_termination_and_truncation_flags(trajectory):
  _, _, tr, states, _, _ = trajectory
  expected_term = np.zeros((20, NUM_ENVS), np.float32)
  expected_term[FALL_STEP - 1] = 1.0          # step 8: fell
  expected_trunc = np.zeros((20, NUM_ENVS), np.float32)
  expected_trunc[FALL_STEP + EPISODE_LENGTH - 1] = 1.0  # step 18: time limit
  np.testing.assert_array_equal(tr.termination, expected_term)
  np.testing.assert_array_equal(tr.truncation, expected_trunc)
  np.testing.assert_array_equal(states.done, expected_term + expected_trunc)
  assert tr.termination.dtype == jnp.float32
  assert tr.truncation.dtype == jnp.float32
  # Episode lengths count 1..8 (the fall), 1..10 (the time limit), then 1, 2:
  # each episode restarts its count after a done, also after a time limit
  # (tests/test_done_flag.py checks the same on MJX halfcheetah, whose step
  # never writes done).
  expected_len = np.concatenate([np.arange(1, FALL_STEP + 1),
                                 np.arange(1, EPISODE_LENGTH + 1), [1, 2]])
  np.testing.assert_array_equal(states.info['episode_length'],
                                np.tile(expected_len[:, None], (1, NUM_ENVS)))
  # Episode returns reported at the done steps.
  np.testing.assert_allclose(states.info['episode_return'][FALL_STEP - 1],
                             tr.reward[:FALL_STEP].sum(0), rtol=1e-6)
  np.testing.assert_allclose(states.info['episode_return'][17],
                             tr.reward[FALL_STEP:18].sum(0), rtol=1e-6)


def test_observations_chain_and_reset_obs(trajectory):
  _, _, tr, states, _, _ = trajectory
  done = np.asarray(states.done)
  # Within an episode, s_{t+1} of one transition is s_t of the next.
  for t in range(19):
    for e in range(NUM_ENVS):
      if done[t, e]:
        # The next transition starts from the auto-reset obs, not s_{t+1}.
        assert np.abs(tr.next_observation[t, e]
                      - tr.observation[t + 1, e]).max() > 1e-2
        np.testing.assert_array_equal(tr.observation[t + 1, e],
                                      states.obs[t, e])
      else:
        np.testing.assert_array_equal(tr.next_observation[t, e],
                                      tr.observation[t + 1, e])


def test_transitions_match_base_env_stepped_by_hand(env, base_step, base_reset,
                                                    trajectory):
  """Episode 1 from the reset state, episode 2 from the post-fall reset."""
  state0, actions, tr, states, _, _ = trajectory
  keys = jax.random.key_data(jax.random.split(jax.random.key(3), NUM_ENVS))
  for e in range(NUM_ENVS):
    episodes = [(base_reset(keys[e]), 0, FALL_STEP),
                (_slice(_slice(states, FALL_STEP - 1), e).replace(info={}),
                 FALL_STEP, 18)]
    for s, start, stop in episodes:
      np.testing.assert_allclose(s.obs, tr.observation[start, e], atol=1e-6)
      for t in range(start, stop):
        s = base_step(s, actions[t, e])
        np.testing.assert_allclose(s.obs, tr.next_observation[t, e],
                                   rtol=1e-5, atol=1e-5)
        np.testing.assert_allclose(s.reward, tr.reward[t, e], rtol=1e-5,
                                   atol=1e-5)
        assert float(s.done) == float(tr.termination[t, e])
  # The base env confirms the fall at step 8 and the fresh reset differs
  # from the first episode's initial state.
  assert np.abs(states.obs[FALL_STEP - 1] - state0.obs).max() > 1e-4


def test_fresh_reset_false_restarts_from_first_state():
  """After the time limit of 2 the env restarts from the state it started
  from (a fresh reset would draw a new one), and the next step repeats the
  first. The wrapper's restart does not depend on the env: point_goal (pure
  jax.numpy, random start x ~ U(-1, 1)) compiles in a fraction of hopper's
  time; hopper's state types under fresh_reset=True are
  test_step_keeps_state_types'."""
  env_same = rollout.make_env(
      dataclasses.replace(GOAL_ENV, episode_length=2), fresh_reset=False)
  state0 = rollout.reset(env_same, jax.random.key(5), NUM_ENVS)
  traces = []

  def counted_step(state, action):
    traces.append(1)
    return rollout.step(env_same, state, action)

  step = jax.jit(counted_step)
  action = jnp.where(state0.obs > 0, -0.5, 0.5)   # toward 0: never clipped
  s1, tr1 = step(state0, action)
  s2, tr2 = step(s1, action)
  _, tr3 = step(s2, action)
  # The state keeps its dtypes and weak types across steps: no retrace.
  assert len(traces) == 1
  np.testing.assert_array_equal(tr2.truncation, [1.0, 1.0])
  np.testing.assert_array_equal(s2.obs, state0.obs)
  np.testing.assert_array_equal(tr2.observation, tr1.next_observation)
  assert np.abs(tr2.next_observation - state0.obs).min() > 1e-3   # it moved
  np.testing.assert_array_equal(tr3.next_observation, tr1.next_observation)
  np.testing.assert_array_equal(tr3.reward, tr1.reward)
  # with fresh resets the env restarts elsewhere
  env_fresh = rollout.make_env(dataclasses.replace(GOAL_ENV, episode_length=2))
  fresh = rollout.reset(env_fresh, jax.random.key(5), NUM_ENVS)
  step_fresh = jax.jit(functools.partial(rollout.step, env_fresh))
  for _ in range(2):
    fresh, _ = step_fresh(fresh, action)
  assert np.abs(fresh.obs - state0.obs).min() > 1e-3


def test_evaluate_matches_python_loop(env, base_step, base_reset):
  """Fixed deterministic policy; episodes fall before the time limit of 30."""
  w = jax.random.normal(jax.random.key(11), (11, 3)) * 0.3

  def policy_fn(obs):
    return jnp.clip(-0.8 + jnp.tanh(obs @ w), -1.0, 1.0)

  num_episodes, episode_length = 3, 30
  key = jax.random.key(7)
  returns, lengths = jax.jit(functools.partial(
      rollout.evaluate_episodes, env, policy_fn, num_episodes=num_episodes,
      episode_length=episode_length))(key)
  # `evaluate` is the returns half of `evaluate_episodes` (shape check only:
  # running it too would cost another compile).
  only_returns = jax.eval_shape(functools.partial(
      rollout.evaluate, env, policy_fn, num_episodes=num_episodes,
      episode_length=episode_length), key)
  assert only_returns.shape == (num_episodes,)
  assert only_returns.dtype == jnp.float32

  keys = jax.random.key_data(jax.random.split(key, num_episodes))
  ref_returns, ref_lengths = [], []
  for i in range(num_episodes):
    s = base_reset(keys[i])
    total, n = 0.0, 0
    for _ in range(episode_length):
      s = base_step(s, policy_fn(s.obs[None])[0])
      total += float(s.reward)
      n += 1
      if float(s.done):
        break
    ref_returns.append(total)
    ref_lengths.append(n)
  np.testing.assert_array_equal(lengths, ref_lengths)
  assert max(ref_lengths) < episode_length  # the done mask was exercised
  np.testing.assert_allclose(returns, ref_returns, rtol=1e-5, atol=1e-5)

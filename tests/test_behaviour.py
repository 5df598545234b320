"""The learning checks' read-outs: IQM and its bootstrap CI (against hand-computed
values), and the behaviour figure (episode length, forward velocity) of a policy and of
the demonstrations, read from the same observation entry."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from swil_jax import rollout
from swil_jax.config import EnvConfig
from tests.test_data import load_script

common = load_script("common")


def test_iqm_is_the_mean_of_the_middle_half():
  assert common.iqm([8, 1, 7, 2, 6, 3, 5, 4]) == 4.5           # mean of 3, 4, 5, 6
  assert common.iqm([1, 2, 3, 100]) == 2.5                     # 1 and 100 dropped
  assert common.iqm([0.2, 0.9]) == pytest.approx(0.55)          # < 4 values: the mean
  assert common.iqm([1, 2, 3, 4, 5]) == 3.0                    # floor(5/4) = 1 each end


def test_bootstrap_ci_against_hand_computed_cases():
  # two seeds a < b: resamples {a,a}, {a,b}, {b,a}, {b,b} have IQM a, (a+b)/2, (a+b)/2, b
  # with probabilities 1/4, 1/2, 1/4: the 2.5% and 97.5% quantiles are a and b.
  assert common.bootstrap_ci([0.3, 0.9]) == (pytest.approx(0.3), pytest.approx(0.9))
  # one value: no spread
  assert common.bootstrap_ci([0.7]) == (pytest.approx(0.7), pytest.approx(0.7))
  # a 50% interval of the mean of {0, 1} over 2 draws: mean 0.5 has probability 1/2, so
  # the 25% and 75% quantiles are both 0.5
  lo, hi = common.bootstrap_ci([0.0, 1.0], np.mean, level=0.5)
  assert lo == pytest.approx(0.5) and hi == pytest.approx(0.5)
  # repeatable, and it brackets the statistic
  x = np.random.default_rng(1).normal(size=12)
  assert common.bootstrap_ci(x) == common.bootstrap_ci(x)
  lo, hi = common.bootstrap_ci(x)
  assert lo < common.iqm(x) < hi
  with pytest.raises(ValueError, match="at least one"):
    common.bootstrap_ci([])


@pytest.fixture(scope="module")
def hopper():
  """Positional hopper and its base env's jitted reset (raw keys) and step, shared by the
  tests below (each compiled once)."""
  env = rollout.make_env(EnvConfig(name="hopper", backend="positional"))
  return env, jax.jit(env.unwrapped.reset), jax.jit(env.unwrapped.step)


def test_forward_velocity_index_reads_the_root_x_velocity(hopper):
  """obs[FORWARD_VELOCITY_OBS_INDEX] is the root's x velocity: its mean over an episode
  equals the root's displacement / time (Brax's own x_velocity metric, averaged)."""
  _, reset, step = hopper
  idx = rollout.FORWARD_VELOCITY_OBS_INDEX["hopper"]
  state = reset(jax.random.key_data(jax.random.key(0)))
  obs_v, metric_v = [], []
  for i in range(30):
    state = step(state, jnp.full((3,), 0.3 * np.sin(i / 3.0)))
    obs_v.append(float(state.obs[idx]))
    metric_v.append(float(state.metrics["x_velocity"]))
  # the observed velocity is the end-of-step qvel, the metric a finite difference of x
  # over the step: they agree on average
  assert abs(np.mean(obs_v) - np.mean(metric_v)) < 0.1 * max(1e-3, np.std(metric_v)) + 0.05
  assert np.std(obs_v) > 0


def test_evaluate_behaviour_counts_steps_and_averages_velocity(hopper):
  """A policy that falls: returns and lengths are those of a Python loop over the base env
  (each episode until its first done; tests/test_rollout.py checks evaluate_episodes
  against the same loop), the velocity the mean of obs[idx] over the observations each
  episode acted on."""
  env, reset, step = hopper
  idx = rollout.FORWARD_VELOCITY_OBS_INDEX["hopper"]
  policy = lambda obs: jnp.ones((obs.shape[0], 3))
  key = jax.random.key(3)
  ret, length, vel = jax.jit(lambda k: rollout.evaluate_behaviour(
      env, policy, k, num_episodes=3, episode_length=200, velocity_index=idx))(key)
  want_ret, want_len, want_vel = [], [], []
  for k in jax.random.key_data(jax.random.split(key, 3)):
    state, total, seen = reset(k), 0.0, []
    for _ in range(200):
      seen.append(float(state.obs[idx]))
      state = step(state, jnp.ones((3,)))
      total += float(state.reward)
      if float(state.done):
        break
    want_ret.append(total)
    want_len.append(len(seen))
    want_vel.append(np.mean(seen))
  np.testing.assert_array_equal(length, want_len)
  assert max(want_len) < 200   # full throttle falls: the done mask was exercised
  # the same episodes; the scan and the one-step program fuse the physics differently
  # (measured: returns 6e-8 relative, velocities 7e-8 apart, episodes of 93-97 steps)
  np.testing.assert_allclose(ret, want_ret, rtol=1e-5)
  np.testing.assert_allclose(vel, want_vel, rtol=1e-5, atol=1e-6)


def test_demo_behaviour_of_the_shipped_hopper_demos():
  """The shipped expert hopper runs the full 1000 steps, forward."""
  b = common.demo_behaviour("data/hopper", "hopper")
  assert b["episodes"] == 10 and b["length_mean"] == 1000.0
  assert 1.0 < b["forward_velocity_mean"] < 5.0

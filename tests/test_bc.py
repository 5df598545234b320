"""Behaviour cloning: losses vs NumPy, warm start of SAC's policy, and the --algo bc pipeline."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from conftest import GOAL_ENV
from swil_jax import rollout
from swil_jax import sharding
from swil_jax.learners import bc
from swil_jax import algorithms
from swil_jax import demos as demos_lib
from swil_jax import sac as sac_lib
from swil_jax.config import EnvConfig, SACConfig, TrainConfig
from swil_jax.types import Transition


def scripted_pendulum_action(obs):
  """A smooth PD law on the pole (gains 3, 0.5): the function the unit tests clone."""
  return jnp.clip(3.0 * obs[..., 1:2] + 0.5 * obs[..., 3:4], -1.0, 1.0)


def _nets_state(normalize=False, hidden=(32, 32)):
  cfg = SACConfig(policy_hidden=hidden, q_hidden=(8,), normalize_observations=normalize)
  nets = sac_lib.make_networks(4, 1, cfg)
  # jitted: one small program instead of one per op of the initialisers
  return nets, jax.jit(lambda key: sac_lib.init(nets, key, cfg))(jax.random.key(0))


def _pendulum_like(n, seed=0):
  """Observations around the pendulum's operating range, actions of the scripted PD."""
  rng = np.random.default_rng(seed)
  obs = jnp.asarray(rng.normal(0.0, [0.1, 0.05, 0.1, 0.2], (n, 4)), jnp.float32)
  act = scripted_pendulum_action(obs)
  return Transition(observation=obs, action=act, reward=jnp.ones(n),
                    next_observation=obs, termination=jnp.zeros(n), truncation=jnp.zeros(n))


def test_losses_vs_numpy_tanh_gaussian():
  nets, state = _nets_state(hidden=(8,))
  rng = np.random.default_rng(1)
  batch = Transition(observation=jnp.asarray(rng.normal(size=(5, 4)), jnp.float32),
                     action=jnp.asarray([[0.3], [-0.9], [0.0], [0.99], [-0.2]], jnp.float32),
                     reward=jnp.zeros(5), next_observation=jnp.zeros((5, 4)),
                     termination=jnp.zeros(5), truncation=jnp.zeros(5))

  @jax.jit   # one program instead of one per op
  def losses(state, batch):
    mse, _ = bc.bc_loss(nets, state, state.policy_params, batch, loss="mse")
    nll, m = bc.bc_loss(nets, state, state.policy_params, batch, loss="nll")
    return nets.policy.apply(state.policy_params, batch.observation), mse, nll, m

  (mean, log_std), mse, nll, m = losses(state, batch)
  mean, log_std = (np.asarray(x, np.float64)[:, 0] for x in (mean, log_std))
  a = np.asarray(batch.action, np.float64)[:, 0]
  np.testing.assert_allclose(mse, np.mean((np.tanh(mean) - a) ** 2), rtol=1e-5)
  # log pi(a|s) = log N(atanh a; mean, std^2) - log(1 - a^2).
  u, std = np.arctanh(a), np.exp(log_std)
  log_pi = (-0.5 * ((u - mean) / std) ** 2 - log_std - 0.5 * np.log(2 * np.pi)
            - np.log(1 - a ** 2))
  np.testing.assert_allclose(nll, -np.mean(log_pi), rtol=1e-4)
  np.testing.assert_allclose(m["bc_action_mse"], mse, rtol=1e-6)
  with pytest.raises(ValueError, match="loss must be one of"):
    bc.bc_loss(nets, state, state.policy_params, batch, loss="l1")


@pytest.mark.parametrize("loss", ["mse", "nll"])
def test_pretrain_clones_the_scripted_controller_and_keeps_the_critic(loss):
  nets, state = _nets_state(normalize=True)
  expert = _pendulum_like(2048)
  test = _pendulum_like(512, seed=7)
  before, _ = bc.bc_loss(nets, state, state.policy_params, test, loss="mse")
  new = jax.jit(lambda s, e, k: bc.pretrain(nets, s, e, k, 400, batch_size=128,
                                            learning_rate=1e-3, loss=loss))(
      state, expert, jax.random.key(1))
  after, _ = bc.bc_loss(nets, new, new.policy_params, test, loss="mse")
  assert float(after) < 0.05 * float(before) and float(after) < 2e-3, (before, after)
  # Only the policy and the normalizer changed; the normalizer holds the demo statistics.
  jax.tree.map(np.testing.assert_array_equal, new.q_params, state.q_params)
  np.testing.assert_allclose(new.normalizer.mean, np.asarray(expert.observation).mean(0),
                             rtol=1e-4, atol=1e-6)
  np.testing.assert_allclose(new.normalizer.m2 / new.normalizer.count,
                             np.asarray(expert.observation).var(0), rtol=1e-3)
  assert int(new.steps) == 0


def test_make_pipeline_rejects_bad_settings():
  cfg = TrainConfig(env=EnvConfig(name="inverted_pendulum", backend="positional"))
  env = rollout.make_env(cfg.env)
  with pytest.raises(ValueError, match="bc.loss"):
    bc.make_pipeline(cfg, env, env, None, bc_cfg=bc.BCConfig(loss="huber"))
  with pytest.raises(ValueError, match="bc.steps_per_chunk"):
    bc.make_pipeline(cfg, env, env, None, bc_cfg=bc.BCConfig(steps_per_chunk=0))


def test_bc_pipeline_reaches_the_demo_return(goal_demos):
  # point_goal (conftest.GOAL_ENV): its programs compile in a fraction of
  # inverted_pendulum's; the 4 scripted demos are the only way to its reward.
  cfg = TrainConfig(env=GOAL_ENV, algo="bc", demos=goal_demos, num_demos=4, eval_episodes=8,
                    eval_every=10_000, sac=SACConfig(policy_hidden=(32, 32), q_hidden=(8,)))
  env = rollout.make_env(cfg.env)
  expert = demos_lib.load_expert(cfg, rollout.obs_size(env), rollout.action_size(env))
  assert 40 < expert.return_mean < GOAL_ENV.episode_length   # measured: 44.4 of at most 50
  imit = algorithms.make_reward("bc", cfg, rollout.obs_size(env), rollout.action_size(env))
  pipe = sharding.compile_pipeline(bc.make_pipeline(
      cfg, env, env, imit, bc_cfg=bc.BCConfig(num_steps=1500, steps_per_chunk=500)))
  assert pipe.schedule.num_chunks == 3 and pipe.schedule.chunk_env_steps == 0
  keys = jax.random.split(jax.random.key(0), 1)
  state = pipe.init(keys, expert.transitions)
  untrained = np.asarray(pipe.evaluate(state, keys))
  for _ in range(pipe.schedule.num_chunks):
    state, m = pipe.chunk(state, expert.transitions)
  assert float(m["bc_loss"][0]) < 1e-3 and int(m["nonfinite_params"][0]) == 0
  assert int(state.env_steps[0]) == 0 and int(state.bc_steps[0]) == 1500
  returns = np.asarray(pipe.evaluate(state, keys))
  # Measured: 0.99 of the demos' mean return (the evaluation's starts are other draws
  # than the demos'); the untrained policy's 0.03.
  assert returns.shape == (1, 8) and returns.mean() >= 0.98 * expert.return_mean, returns
  assert untrained.mean() < 0.2 * expert.return_mean, untrained
  # The trainer's policy saving reads state.sac.
  assert isinstance(state.sac, sac_lib.SACState)

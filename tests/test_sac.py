"""Tests for swil_jax.sac: probe problems (rejax style) and hand-checked steps."""
import dataclasses
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from swil_jax import sac
from swil_jax.config import SACConfig
from swil_jax.types import Transition

OBS, ACT, BATCH = 3, 2, 64
# alpha lr 3e-4 and an actor step on every update (the max-sw preset's SAC settings; the
# defaults are the authors' SAC, alpha lr tied to q lr and policy delay 2): the probes
# below count on every update stepping the actor and alpha.
SMALL = SACConfig(policy_hidden=(32, 32), q_hidden=(32, 32), batch_size=BATCH,
                  alpha_lr=3e-4, policy_delay=1)


def _random_batch(key, *, reward, termination, truncation, obs_scale=1.0):
  """Synthetic batch: obs, next obs ~ N(0, obs_scale^2), actions ~ U(-1, 1).

  obs_scale 0 is a single-state probe env (all observations 0).
  """
  key_obs, key_next, key_act = jax.random.split(key, 3)
  action = jax.random.uniform(key_act, (BATCH, ACT), minval=-1, maxval=1)
  return Transition(
      observation=obs_scale * jax.random.normal(key_obs, (BATCH, OBS)),
      action=action,
      reward=reward(action),
      next_observation=obs_scale * jax.random.normal(key_next, (BATCH, OBS)),
      termination=jnp.full((BATCH,), termination, jnp.float32),
      truncation=jnp.full((BATCH,), truncation, jnp.float32))


NETS = sac.make_networks(OBS, ACT, SMALL)


class Probe(NamedTuple):
  """The settings of one probe run. All of them are arguments of one compiled program
  (`_probe_steps`), so the probes share its compile: the SACConfig that sac.update sees
  holds them as traced scalars, which it uses only arithmetically (Adam's step sizes, the
  TD target, the Polyak rate, the target entropy), the same math as Python floats.
  The batch reward is const - quadratic * sum((a - 0.5)^2)."""
  q_lr: float = SMALL.q_lr
  policy_lr: float = SMALL.policy_lr
  alpha_lr: float = SMALL.alpha_lr
  discount: float = SMALL.discount
  tau: float = SMALL.tau
  target_entropy_scale: float = SMALL.target_entropy_scale
  init_alpha: float = SMALL.init_alpha
  reward_const: float = 0.0
  reward_quadratic: float = 0.0
  termination: float = 0.0
  truncation: float = 0.0
  obs_scale: float = 1.0


PROBE_STEPS = 10   # SAC updates per call of the probe program


@jax.jit
def _probe_steps(probe, state, key):
  """PROBE_STEPS SAC updates of `probe`'s settings on fresh synthetic batches."""
  cfg = dataclasses.replace(SMALL, q_lr=probe.q_lr, policy_lr=probe.policy_lr,
                            alpha_lr=probe.alpha_lr, discount=probe.discount, tau=probe.tau,
                            target_entropy_scale=probe.target_entropy_scale)
  reward = lambda a: (probe.reward_const
                      - probe.reward_quadratic * jnp.sum(jnp.square(a - 0.5), axis=-1))

  def body(state, key):
    key_batch, key_update = jax.random.split(key)
    batch = _random_batch(key_batch, reward=reward, termination=probe.termination,
                          truncation=probe.truncation, obs_scale=probe.obs_scale)
    return sac.update(NETS, state, batch, key_update, cfg)

  return jax.lax.scan(body, state, jax.random.split(key, PROBE_STEPS))


_init = jax.jit(lambda key: sac.init(NETS, key, SMALL))


def _train(probe, num_steps, seed=0):
  """num_steps SAC updates of `probe` (calls of the probe program), from sac.init with
  log alpha = log(probe.init_alpha); the metrics of every update, in order."""
  assert num_steps % PROBE_STEPS == 0
  key_init, key_loop = jax.random.split(jax.random.key(seed))
  state = _init(key_init)
  state = state.replace(log_alpha=jnp.log(jnp.float32(probe.init_alpha)))
  probe = Probe(*(jnp.float32(v) for v in probe))
  metrics = []
  for key in jax.random.split(key_loop, num_steps // PROBE_STEPS):
    state, m = _probe_steps(probe, state, key)
    metrics.append(m)
  return NETS, state, jax.tree.map(lambda *x: np.concatenate(x), *metrics)


def _q_on_fresh_batch(nets, state, probe):
  batch = _random_batch(jax.random.key(123), reward=lambda a: jnp.zeros(a.shape[0]),
                        termination=0.0, truncation=0.0, obs_scale=probe.obs_scale)
  return np.asarray(nets.q.apply(state.q_params, batch.observation,
                                 batch.action))


def test_one_step_probe_learns_terminal_reward():
  # Single-state probe env: reward 2, termination 1: Q = 2.
  # Ignoring termination would give 2 / (1 - 0.9) = 20.
  probe = Probe(q_lr=3e-3, discount=0.9, reward_const=2.0, termination=1.0, obs_scale=0.0)
  nets, state, metrics = _train(probe, 300)
  q = _q_on_fresh_batch(nets, state, probe)
  assert q.shape == (BATCH, 2)
  np.testing.assert_allclose(q, 2.0, atol=0.1)
  np.testing.assert_allclose(metrics['target_q_mean'], 2.0, rtol=1e-6)
  assert np.all(np.isfinite(jax.tree.leaves(metrics)))
  assert int(state.steps) == 300


def test_discount_probe_bootstraps_through_truncation():
  # Single state, constant reward 1, termination 0, truncation 1 (time limits
  # must not stop bootstrapping), gamma 0.5, alpha ~ 0: Q = 1 / (1 - 0.5) = 2.
  # Treating truncation as terminal would give 1; a wrong discount (e.g. 0.9)
  # 10.
  probe = Probe(q_lr=3e-3, discount=0.5, tau=0.5, init_alpha=1e-6, alpha_lr=0.0,
                reward_const=1.0, termination=0.0, truncation=1.0, obs_scale=0.0)
  nets, state, _ = _train(probe, 400)
  np.testing.assert_allclose(_q_on_fresh_batch(nets, state, probe), 2.0,
                             atol=0.1)


def test_actor_probe_finds_best_action():
  # Single-state bandit, reward -sum (a - 0.5)^2: the greedy action is 0.5
  # per dimension (the initial policy's is ~0); small fixed alpha. After 1000 updates the
  # greedy action is within 0.075 of 0.5 on seeds 0-5 (measured); after 600 some seeds
  # are still 0.1-0.15 short.
  probe = Probe(q_lr=3e-3, policy_lr=3e-3, init_alpha=1e-3, alpha_lr=0.0,
                reward_quadratic=1.0, termination=1.0, obs_scale=0.0)
  nets, state, _ = _train(probe, 1000)
  action = sac.act(nets, state, jnp.zeros((1, OBS)), None, deterministic=True)
  np.testing.assert_allclose(action, 0.5, atol=0.1)


@pytest.mark.parametrize('scale', [1.0, -3.0])
def test_alpha_moves_toward_target_entropy(scale):
  # Policy frozen (policy_lr 0). Adam's first step on log_alpha is exactly
  # -alpha_lr * sign(grad), grad = -alpha * (mean log pi + target) =
  # alpha * (entropy - target). Target -2 (scale 1) is below the initial
  # entropy (log_std ~ -1.5 per dim) -> alpha falls; target +6 (scale -3)
  # is above it -> alpha rises.
  probe = Probe(policy_lr=0.0, alpha_lr=1e-2, init_alpha=0.5, target_entropy_scale=scale,
                termination=1.0)
  target = -scale * ACT
  _, state, metrics = _train(probe, 30)
  entropy, alpha = np.asarray(metrics['entropy']), np.asarray(metrics['alpha'])
  sign = np.sign(entropy[0] - target)
  assert sign == (-1.0 if scale < 0 else 1.0)
  # metrics['alpha'][t] is alpha before step t.
  np.testing.assert_allclose(alpha[0], 0.5, rtol=1e-6)
  np.testing.assert_allclose(np.log(alpha[1]), np.log(0.5) - 1e-2 * sign,
                             atol=1e-6)
  # The entropy stays on the same side, so log_alpha moves by ~30 * lr (each
  # Adam step is ~lr for a gradient of constant sign; the batch estimate of the
  # entropy varies, so the steps are a little shorter or longer: measured 0.91-0.97
  # of 30 lr for scale 1 and 1.02-1.03 for scale -3 on seeds 0-3).
  assert np.all(np.sign(entropy - target) == sign)
  moved = float(state.log_alpha) - np.log(0.5)
  np.testing.assert_allclose(moved, -30 * 1e-2 * sign, rtol=0.1)


# One jitted SAC update (tau 0.1), compiled once: the Polyak test's step and the
# single-seed reference of the vmap test.
POLYAK = dataclasses.replace(SMALL, tau=0.1)
_update = jax.jit(sac.update, static_argnums=(0, 4))


def test_target_update_is_polyak_by_hand():
  nets, cfg = NETS, POLYAK
  state0 = _init(jax.random.key(0))   # sac.init reads no tau: POLYAK's init is SMALL's
  # At init the target equals the online critic.
  for a, b in zip(jax.tree.leaves(state0.q_params),
                  jax.tree.leaves(state0.target_q_params)):
    np.testing.assert_array_equal(a, b)
  batch = _random_batch(jax.random.key(1), reward=lambda a: a[:, 0],
                        termination=0.0, truncation=0.0)
  state1, _ = _update(nets, state0, batch, jax.random.key(2), cfg)
  for new_q, old_target, new_target in zip(
      jax.tree.leaves(state1.q_params), jax.tree.leaves(state0.target_q_params),
      jax.tree.leaves(state1.target_q_params)):
    expected = 0.1 * np.asarray(new_q) + 0.9 * np.asarray(old_target)
    np.testing.assert_allclose(new_target, expected, rtol=1e-6, atol=1e-7)
  # The critic moved, so the target is strictly between old and new.
  diff = sum(float(jnp.abs(a - b).sum()) for a, b in zip(
      jax.tree.leaves(state1.q_params), jax.tree.leaves(state0.q_params)))
  assert diff > 0


def test_fixed_temperature_keeps_alpha_and_the_rest_of_the_update():
  """learn_alpha False: log alpha and its Adam state stay at their initial values over
  updates whose tuned twin moves alpha; the critic and actor steps are the tuned run's
  (the first update uses alpha before its step in both, so they agree exactly)."""
  nets = NETS
  state0 = _init(jax.random.key(0))
  batch = _random_batch(jax.random.key(1), reward=lambda a: a[:, 0],
                        termination=0.0, truncation=0.0)
  fixed = dataclasses.replace(SMALL, learn_alpha=False)
  tuned1, _ = _update(nets, state0, batch, jax.random.key(2), SMALL)
  fixed1, m = _update(nets, state0, batch, jax.random.key(2), fixed)
  assert float(tuned1.log_alpha) != float(state0.log_alpha)
  assert float(fixed1.log_alpha) == float(state0.log_alpha)
  for a, b in zip(jax.tree.leaves(fixed1.alpha_opt_state),
                  jax.tree.leaves(state0.alpha_opt_state)):
    np.testing.assert_array_equal(a, b)
  for a, b in zip(jax.tree.leaves((fixed1.q_params, fixed1.policy_params)),
                  jax.tree.leaves((tuned1.q_params, tuned1.policy_params))):
    np.testing.assert_array_equal(a, b)
  state = fixed1
  for i in range(3, 8):
    state, m = _update(nets, state, batch, jax.random.key(i), fixed)
  np.testing.assert_allclose(float(m["alpha"]), float(jnp.exp(state0.log_alpha)), rtol=0)
  assert int(state.steps) == 6


def test_log_prob_matches_formula_and_samples():
  nets, state = NETS, _init(jax.random.key(0))
  obs = jax.random.normal(jax.random.key(1), (8, OBS))
  action, log_prob = sac.sample_and_log_prob(nets, state, obs,
                                             jax.random.key(2))
  assert action.shape == (8, ACT) and log_prob.shape == (8,)
  assert np.all(np.abs(action) < 1)
  # Closed form: log N(atanh a; mu, sigma) - log(1 - a^2), summed over A.
  mean, log_std = (np.asarray(x, np.float64)
                   for x in nets.policy.apply(state.policy_params, obs))
  a = np.asarray(action, np.float64)
  u = np.arctanh(a)
  sigma = np.exp(log_std)
  expected = np.sum(-0.5 * ((u - mean) / sigma) ** 2 - log_std
                    - 0.5 * np.log(2 * np.pi) - np.log(1 - a ** 2), axis=-1)
  np.testing.assert_allclose(log_prob, expected, rtol=1e-4, atol=1e-4)
  np.testing.assert_allclose(sac.policy_log_prob(nets, state, obs, action),
                             expected, rtol=1e-4, atol=1e-4)
  assert np.all((log_std >= sac.LOG_STD_MIN) & (log_std <= sac.LOG_STD_MAX))


def test_policy_std_parametrizations_against_hand_computed_values():
  raw = jnp.array([-3.0, 0.0, 0.5, 4.0])
  # log_range: -5 + 3.5 (tanh(raw) + 1); softplus: log(log(1 + e^raw) + 0.001)
  np.testing.assert_allclose(
      np.exp(sac.log_std_from_raw(raw, "log_range")),
      np.exp(-5.0 + 3.5 * (np.tanh(np.asarray(raw, np.float64)) + 1.0)), rtol=1e-5)
  np.testing.assert_allclose(
      np.exp(sac.log_std_from_raw(raw, "softplus")),
      np.log1p(np.exp(np.asarray(raw, np.float64))) + 0.001, rtol=1e-5)
  # at raw 0 (a fresh actor's typical output): e^-1.5 = 0.2231 vs ln 2 + 0.001 = 0.6941
  assert float(jnp.exp(sac.log_std_from_raw(jnp.zeros(()), "log_range"))) == \
      pytest.approx(0.22313, abs=1e-5)
  assert float(jnp.exp(sac.log_std_from_raw(jnp.zeros(()), "softplus"))) == \
      pytest.approx(0.69415, abs=1e-5)
  with pytest.raises(ValueError, match="policy_std"):
    sac.log_std_from_raw(raw, "exp")


def test_softplus_policy_std_reaches_the_actor_and_its_log_prob():
  cfg = dataclasses.replace(SMALL, policy_std="softplus")
  nets = sac.make_networks(OBS, ACT, cfg)
  state = sac.init(nets, jax.random.key(0), cfg)
  obs = jax.random.normal(jax.random.key(1), (4096, OBS))
  mean, log_std = nets.policy.apply(state.policy_params, obs)
  # the same params under the default parametrization give the tanh-ranged std
  _, log_std_default = NETS.policy.apply(state.policy_params, obs)
  raw = np.arctanh((np.asarray(log_std_default, np.float64) + 5.0) / 3.5 - 1.0)
  np.testing.assert_allclose(np.exp(log_std), np.log1p(np.exp(raw)) + 0.001,
                             rtol=1e-3, atol=1e-5)
  # the sampled actions' spread follows the wider std: pre-tanh u = atanh(a) has std
  # sigma around its mean, averaged over observations
  action, log_prob = sac.sample_and_log_prob(nets, state, obs, jax.random.key(2))
  u = np.arctanh(np.clip(np.asarray(action, np.float64), -1 + 1e-6, 1 - 1e-6))
  z = (u - np.asarray(mean)) / np.exp(np.asarray(log_std, np.float64))
  assert np.std(z) == pytest.approx(1.0, abs=0.05)
  np.testing.assert_allclose(sac.policy_log_prob(nets, state, obs, action), log_prob,
                             rtol=1e-3, atol=1e-3)


def test_log_prob_is_a_density_on_the_box():
  # 1-D actions: the density integrates to 1 over (-1, 1).
  nets = sac.make_networks(OBS, 1, SMALL)
  grid = np.linspace(-1 + 1e-6, 1 - 1e-6, 200001)

  @jax.jit   # one program instead of one per op on the 200001-point grid
  def log_prob(actions):
    state = sac.init(nets, jax.random.key(3), SMALL)
    obs = jnp.broadcast_to(jax.random.normal(jax.random.key(4), (OBS,)),
                           (actions.shape[0], OBS))
    return sac.policy_log_prob(nets, state, obs, actions)

  density = np.exp(np.asarray(log_prob(jnp.asarray(grid[:, None])), np.float64))
  np.testing.assert_allclose(np.trapezoid(density, grid), 1.0, atol=2e-3)


def test_act_and_policy_fn():
  nets, state = NETS, _init(jax.random.key(0))
  obs = jax.random.normal(jax.random.key(1), (8, OBS))
  mean, _ = nets.policy.apply(state.policy_params, obs)
  det = sac.act(nets, state, obs, None, deterministic=True)
  np.testing.assert_allclose(det, jnp.tanh(mean), rtol=1e-6)
  np.testing.assert_array_equal(sac.make_policy_fn(nets, state)(obs), det)
  key = jax.random.key(2)
  stoch = sac.act(nets, state, obs, key, deterministic=False)
  np.testing.assert_array_equal(
      sac.make_policy_fn(nets, state, deterministic=False)(obs, key), stoch)
  np.testing.assert_array_equal(
      stoch, sac.sample_and_log_prob(nets, state, obs, key)[0])
  assert float(jnp.abs(stoch - det).max()) > 1e-3
  with pytest.raises(ValueError, match='key'):
    sac.act(nets, state, obs, None, deterministic=False)


def test_normalizer_matches_numpy_and_disabled_is_identity():
  cfg = dataclasses.replace(SMALL, normalize_observations=True)
  nets = sac.make_networks(OBS, ACT, cfg)
  state = sac.init(nets, jax.random.key(0), cfg)
  obs = jnp.array([[1.0, 5.0, -2.0]])
  # Empty statistics are the identity.
  np.testing.assert_array_equal(sac.normalize(state.normalizer, obs), obs)
  rng = np.random.default_rng(0)
  chunks = [rng.normal(3.0, 2.0, (n, OBS)).astype(np.float32)
            for n in (5, 17, 1, 40)]
  update = jax.jit(sac.update_normalizer)
  for chunk in chunks:
    state = update(state, jnp.asarray(chunk))
  all_obs = np.concatenate(chunks)
  np.testing.assert_allclose(state.normalizer.mean, all_obs.mean(0), rtol=1e-5)
  np.testing.assert_allclose(state.normalizer.m2 / state.normalizer.count,
                             all_obs.var(0), rtol=1e-4)
  assert float(state.normalizer.count) == 63
  expected = np.clip((np.asarray(obs) - all_obs.mean(0)) / all_obs.std(0),
                     -10, 10)
  np.testing.assert_allclose(sac.normalize(state.normalizer, obs), expected,
                             rtol=1e-4)
  # Disabled: update_normalizer is a no-op, policies see raw observations.
  plain = sac.init(nets, jax.random.key(0), SMALL)
  same = sac.update_normalizer(plain, jnp.asarray(chunks[0]))
  assert float(same.normalizer.count) == 0
  np.testing.assert_array_equal(sac.normalize(same.normalizer, obs), obs)


def test_vmap_over_seeds_matches_single_seed():
  nets, cfg = NETS, POLYAK

  def one(key):
    key_init, key_batch, key_update = jax.random.split(key, 3)
    state = sac.init(nets, key_init, cfg)
    batch = _random_batch(key_batch, reward=lambda a: a[:, 0],
                          termination=0.0, truncation=0.0)
    return sac.update(nets, state, batch, key_update, cfg)

  keys = jax.random.split(jax.random.key(9), 3)
  states, metrics = jax.jit(jax.vmap(one))(keys)
  # Seed 1 on its own: sac.init jitted unbatched, the batch op by op, the update jitted
  # unbatched (the Polyak test's program).
  key_init, key_batch, key_update = jax.random.split(keys[1], 3)
  batch = _random_batch(key_batch, reward=lambda a: a[:, 0], termination=0.0, truncation=0.0)
  single_state, single_metrics = _update(nets, _init(key_init), batch, key_update, cfg)
  for a, b in zip(jax.tree.leaves((states, metrics)),
                  jax.tree.leaves((single_state, single_metrics))):
    np.testing.assert_allclose(a[1], b, rtol=1e-5, atol=1e-6)
  assert set(metrics) >= {'q_loss', 'policy_loss', 'alpha_loss', 'alpha',
                          'entropy', 'q_mean'}


def test_bad_config_raises():
  with pytest.raises(ValueError, match='init_alpha'):
    nets = sac.make_networks(OBS, ACT, SMALL)
    sac.init(nets, jax.random.key(0), dataclasses.replace(SMALL,
                                                          init_alpha=0.0))
  with pytest.raises(ValueError, match='action_size'):
    sac.make_networks(OBS, 0, SMALL)


# ----------------------------------------------------------------------------- the prefill

@pytest.mark.parametrize("prefill_actions", ["uniform", "policy"])
def test_prefill_actions_uniform_or_the_initial_policys(prefill_actions):
  """The replay's first learning_starts rows are the prefill: uniform actions in [-1, 1]
  (std 1/sqrt(3) = 0.577 per dimension), or the initial policy's samples, whose log std at
  init is near the log_range midpoint -1.5 (std 0.22 before the tanh)."""
  from conftest import GOAL_ENV
  from swil_jax import train
  from swil_jax.config import TrainConfig
  prefill = 256
  cfg = TrainConfig(env=GOAL_ENV, algo="sac", num_envs=4, total_steps=prefill + 64,
                    learning_starts=prefill, log_every=64, eval_every=64, eval_episodes=1,
                    checkpoint_every=0, buffer_size=1024, prefill_actions=prefill_actions,
                    sac=SACConfig(batch_size=32, policy_hidden=(16, 16), q_hidden=(16, 16)))
  result = train.train(cfg)
  actions = np.asarray(result.state.replay.data.action[0, :prefill], np.float64)
  assert actions.shape[0] == prefill and np.all(np.abs(actions) <= 1)
  if prefill_actions == "uniform":
    assert np.std(actions) == pytest.approx(1 / np.sqrt(3), abs=0.04)
    assert np.mean(np.abs(actions) > 0.5) == pytest.approx(0.5, abs=0.06)
  else:
    assert 0.1 < np.std(actions) < 0.35
    assert np.mean(np.abs(actions) > 0.9) < 0.01   # a uniform prefill puts 10% there


def test_fresh_nets_start_at_braxs_weight_scale():
  """Our SAC's Dense kernels (flax's lecun_normal: a truncated normal) and Brax's SAC's
  (lecun_uniform) differ in shape only: layer by layer, at ant's sizes (27 obs, 8 actions,
  256 x 256), both have variance 1 / fan_in (to 10%) and zero biases, so a fresh actor and
  critic of ours start at the scale of Brax's."""
  from brax.training.agents.sac import networks as brax_sac
  o, a = 27, 8
  nets = sac.make_networks(o, a, SACConfig(policy_hidden=(256, 256), q_hidden=(256, 256)))
  ours = sac.init(nets, jax.random.key(0), SACConfig())
  theirs = brax_sac.make_sac_networks(o, a, hidden_layer_sizes=(256, 256))
  brax_policy = theirs.policy_network.init(jax.random.PRNGKey(0))
  brax_q = theirs.q_network.init(jax.random.PRNGKey(1))

  def layers(tree):   # [(kernel, bias)] in layer order, every MLP of the tree
    flat = jax.tree_util.tree_flatten_with_path(tree)[0]
    named = {jax.tree_util.keystr(p): np.asarray(x) for p, x in flat}
    kernels = sorted(k for k in named if k.endswith("['kernel']"))
    return [(named[k], named[k.replace("['kernel']", "['bias']")]) for k in kernels]

  for mine, brax in ((ours.policy_params, brax_policy), (ours.q_params, brax_q)):
    pairs = list(zip(layers(mine), layers(brax), strict=True))
    assert len(pairs) == (3 if mine is ours.policy_params else 6)
    for (k, b), (bk, bb) in pairs:
      assert k.shape == bk.shape
      expected = 1.0 / k.shape[0]
      if k.size >= 1000:   # the 1-wide Q heads have too few weights for a variance
        np.testing.assert_allclose(k.var(), expected, rtol=0.1)
        np.testing.assert_allclose(bk.var(), expected, rtol=0.1)
      assert not b.any() and not bb.any()

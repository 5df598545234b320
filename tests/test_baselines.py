"""The paper's baselines (GAIL, GAIL-SN, DAC, AIRL, PWIL) against NumPy / hand references."""
import dataclasses
import math
from fractions import Fraction

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from swil_jax import algorithms
from swil_jax.rewards import baselines, projection, spaces
from swil_jax.config import DiscConfig, EnvConfig, RewardConfig, SACConfig, TrainConfig
from swil_jax.rewards.interface import PolicyContext
from swil_jax.types import Transition

O, A = 3, 2


def _cfg(**kw) -> TrainConfig:
  base = TrainConfig(disc=DiscConfig(hidden=(), batch_size=8, learning_rate=1e-2))
  return dataclasses.replace(base, **kw)


def _batch(seed: int, n: int, *, shift: float = 0.0, term_every: int = 0) -> Transition:
  rng = np.random.default_rng(seed)
  term = np.zeros(n, np.float32)
  if term_every:
    term[::term_every] = 1.0
  return Transition(
      observation=jnp.asarray(rng.normal(shift, 1.0, (n, O)), jnp.float32),
      action=jnp.asarray(np.tanh(rng.normal(shift, 1.0, (n, A))), jnp.float32),
      reward=jnp.zeros(n), next_observation=jnp.asarray(rng.normal(shift, 1.0, (n, O)),
                                                        jnp.float32),
      termination=jnp.asarray(term), truncation=jnp.zeros(n))


def _softplus(x):
  return np.logaddexp(0.0, x)


def _sigmoid(x):
  return 1.0 / (1.0 + np.exp(-x))


def _set_dense(variables, path, w, b):
  """Sets kernel/bias of the Dense at `path` (tuple of param keys) in a copy."""
  params = jax.tree.map(lambda x: x, variables["params"])
  d = params
  for k in path:
    d = d[k]
  d["kernel"] = jnp.asarray(np.reshape(w, d["kernel"].shape), jnp.float32)
  d["bias"] = jnp.asarray(np.reshape(b, d["bias"].shape), jnp.float32)
  return {**variables, "params": params}


def _np_features(t: Transition, space: str = "sa") -> np.ndarray:
  assert space == "sa"
  return np.concatenate([np.asarray(t.observation, np.float64),
                         np.asarray(t.action, np.float64)], -1)


def test_every_algorithm_of_the_table_builds_its_own_reward():
  from swil_jax import config, pipeline
  from swil_jax.learners import bc, offpolicy, ppo
  assert set(config.ALGORITHMS) == set(algorithms.TABLE) == {
      "swil", "sac", "gail", "gail-sn", "dac", "airl", "pwil", "gail-ppo", "bc"}
  for name, row in algorithms.TABLE.items():
    cfg = config.TrainConfig(algo=name)
    imit = algorithms.make_reward(name, cfg, 5, 2)
    assert imit.name == name
    assert imit.uses_updates == bool(row.update_batch_fields), name
    if imit.uses_updates:
      assert imit.update_batch_size == row.update_batch_size(cfg)
    assert isinstance(row.learner, pipeline.Learner) and callable(row.reward), name
  # the learners as objects: each row's is its module's own declaration
  assert {n: algorithms.TABLE[n].learner for n in ("swil", "gail-ppo", "bc")} == {
      "swil": offpolicy.LEARNER, "gail-ppo": ppo.LEARNER, "bc": bc.LEARNER}
  assert algorithms.TABLE["dac"].reward is baselines.make_dac
  with pytest.raises(config.ConfigError, match="unknown algo 'gial'; valid: airl, bc, dac"):
    algorithms.make_reward("gial", config.TrainConfig(), 5, 2)


def test_gail_reward_and_entropy_hand_values():
  l = jnp.asarray([0.0, 2.0, -3.0])
  # softplus(0) = log 2 = 0.693147; softplus(2) = log(1 + e^2) = 2.126928;
  # softplus(-3) = log(1 + e^-3) = 0.048587. Equal to -log(1 - sigmoid(l)).
  np.testing.assert_allclose(baselines.gail_reward(l), [0.693147, 2.126928, 0.048587],
                             rtol=1e-5)
  np.testing.assert_allclose(baselines.gail_reward(l), -np.log(1 - _sigmoid(np.asarray(l))),
                             rtol=1e-5)
  # H(1/2) = log 2; p = sigmoid(2) = 0.880797: -p log p - (1-p) log(1-p)
  #   = 0.880797 * 0.126928 + 0.119203 * 2.126928 = 0.111798 + 0.253536 = 0.365334.
  np.testing.assert_allclose(baselines.bernoulli_entropy(l[:2]), [0.693147, 0.365334],
                             rtol=1e-5)


def test_discriminator_loss_with_absorbing_weights_vs_numpy():
  lp, le, la = np.array([0.3, -1.0, 2.0]), np.array([1.5, -0.2]), -0.7
  got = baselines.discriminator_loss(jnp.asarray(lp), jnp.asarray(le), logit_absorbing=la,
                                     absorbing_policy=2.0, absorbing_expert=1.0)
  want = ((_softplus(lp).sum() + 2 * _softplus(la)) / 5
          + (_softplus(-le).sum() + 1 * _softplus(-la)) / 3)
  np.testing.assert_allclose(got, want, rtol=1e-6)
  # Without absorbing samples: mean BCE of each side, summed.
  np.testing.assert_allclose(baselines.discriminator_loss(jnp.asarray(lp), jnp.asarray(le)),
                             _softplus(lp).mean() + _softplus(-le).mean(), rtol=1e-6)


def test_gail_reward_of_a_linear_discriminator_vs_numpy():
  imit = baselines.make_gail(_cfg(), O, A)
  state = imit.init(jax.random.key(0), None)
  w, b = np.array([0.5, -1.0, 0.25, 2.0, -0.5]), 0.3
  state = state.replace(variables=_set_dense(state.variables, ("psi",), w, b))
  t = _batch(1, 6)
  want = _softplus(_np_features(t) @ w + b)
  np.testing.assert_allclose(imit.reward(state, t, PolicyContext()), want, rtol=1e-5)
  # w = 0, b = 0: D = 1/2 everywhere, reward -log(1/2) = log 2.
  state = state.replace(variables=_set_dense(state.variables, ("psi",), 0 * w, 0.0))
  np.testing.assert_allclose(imit.reward(state, t, PolicyContext()), np.full(6, math.log(2)),
                             rtol=1e-6)


def _dac_numpy_loss(w, b, xp, xe, x_abs, n_p, n_e, gp_coef, ent_coef):
  lp, le, la = xp @ w + b, xe @ w + b, x_abs @ w + b
  bce = ((_softplus(lp).sum() + n_p * _softplus(la)) / (len(lp) + n_p)
         + (_softplus(-le).sum() + n_e * _softplus(-la)) / (len(le) + n_e))
  both = np.concatenate([lp, le])
  p = _sigmoid(both)
  ent = np.mean(-p * np.log(p) - (1 - p) * np.log(1 - p))
  gp = (np.linalg.norm(w) - 1.0) ** 2   # a linear logit has gradient w everywhere
  return bce - ent_coef * ent + gp_coef * gp, bce, ent, gp


def test_dac_update_optimizes_bce_minus_entropy_plus_gradient_penalty():
  cfg = _cfg()
  imit = baselines.make_dac(cfg, O, A)
  state = imit.init(jax.random.key(0), None)
  w, b = np.array([0.5, -1.0, 0.25, 2.0, -0.5, 0.7]), 0.3
  state = state.replace(variables=_set_dense(state.variables, ("psi",), w, b))
  policy, expert = _batch(1, 8, term_every=3), _batch(2, 8, shift=0.5, term_every=8)
  xp = np.concatenate([_np_features(policy), np.zeros((8, 1))], -1)
  xe = np.concatenate([_np_features(expert), np.zeros((8, 1))], -1)
  x_abs = np.array([0, 0, 0, 0, 0, 1.0])      # [s_abs = 0, a = 0, indicator 1]
  np.testing.assert_allclose(spaces.absorbing_features(O, A, "sa"), x_abs)
  n_p, n_e = 3.0, 1.0                         # terminations at rows 0, 3, 6 and row 0
  total, bce, ent, gp = _dac_numpy_loss(w, b, xp, xe, x_abs, n_p, n_e, 10.0, 1e-3)
  # jitted: one compilation instead of one per operation of the eager update
  update = jax.jit(lambda s, p, e, k: imit.update(s, p, e, k, PolicyContext()))
  new, m = update(state, policy, expert, jax.random.key(3))
  np.testing.assert_allclose(m["disc_loss"], bce, rtol=1e-5)
  np.testing.assert_allclose(m["disc_entropy"], ent, rtol=1e-5)
  np.testing.assert_allclose(m["disc_gp"], gp, rtol=1e-5)
  # Adam's first step moves each parameter by -lr * sign(grad): compare with the
  # sign of a central finite difference of the NumPy total loss.
  theta = np.concatenate([w, [b]])
  f = lambda th: _dac_numpy_loss(th[:-1], th[-1], xp, xe, x_abs, n_p, n_e, 10.0, 1e-3)[0]
  grad = np.array([(f(theta + 1e-6 * e) - f(theta - 1e-6 * e)) / 2e-6 for e in np.eye(7)])
  p = new.variables["params"]["psi"]
  step = np.concatenate([np.asarray(p["kernel"])[:, 0], np.asarray(p["bias"])]) - theta
  big = np.abs(grad) > 1e-3
  assert big.sum() >= 5
  np.testing.assert_allclose(step[big], -cfg.disc.learning_rate * np.sign(grad[big]),
                             rtol=1e-3)


def test_dac_reward_folds_the_absorbing_tail_into_terminal_transitions():
  cfg = _cfg(sac=SACConfig(discount=0.9))
  imit = baselines.make_dac(cfg, O, A)
  state = imit.init(jax.random.key(0), None)
  w, b = np.array([0.5, -1.0, 0.25, 2.0, -0.5, 0.7]), -0.3
  state = state.replace(variables=_set_dense(state.variables, ("psi",), w, b))
  t = _batch(4, 6, term_every=4)                 # rows 0 and 4 end in the absorbing state
  r_abs = 0.7 - 0.3                              # logit of [0, 0, 0, 0, 0, 1]
  x = np.concatenate([_np_features(t), np.zeros((6, 1))], -1)
  want = x @ w + b + np.asarray(t.termination) * 0.9 / (1 - 0.9) * r_abs
  np.testing.assert_allclose(imit.reward(state, t, PolicyContext()), want, rtol=1e-5)


def test_airl_logits_update_and_reward_vs_numpy():
  cfg = _cfg(sac=SACConfig(discount=0.95))
  imit = baselines.make_airl(cfg, O, A)
  state = imit.init(jax.random.key(0), None)
  wg, bg = np.array([0.4, -0.3, 1.0, 0.2, -0.6]), 0.1
  wh, bh = np.array([0.7, 0.0, -0.5]), 0.25
  v = _set_dense(state.variables, ("g", "psi"), wg, bg)
  state = state.replace(variables=_set_dense(v, ("h", "psi"), wh, bh))
  log_pi = lambda o, a: -jnp.sum(a ** 2, -1) - 0.1 * jnp.sum(o, -1)
  ctx = PolicyContext(log_prob=log_pi)

  def np_logits(t):
    o, a = np.asarray(t.observation, np.float64), np.asarray(t.action, np.float64)
    o2, term = np.asarray(t.next_observation, np.float64), np.asarray(t.termination)
    g = _np_features(t) @ wg + bg
    f = g + 0.95 * (1 - term) * (o2 @ wh + bh) - (o @ wh + bh)
    return f - (-np.sum(a ** 2, -1) - 0.1 * np.sum(o, -1))

  t = _batch(5, 7, term_every=3)
  np.testing.assert_allclose(jax.jit(lambda s, t: imit.reward(s, t, ctx))(state, t),
                             np_logits(t), rtol=1e-5, atol=1e-6)
  policy, expert = _batch(6, 8, term_every=4), _batch(7, 8, shift=0.5)
  _, m = jax.jit(lambda s, p, e, k: imit.update(s, p, e, k, ctx))(
      state, policy, expert, jax.random.key(1))
  lp, le = np_logits(policy), np_logits(expert)
  np.testing.assert_allclose(m["disc_loss"], _softplus(lp).mean() + _softplus(-le).mean(),
                             rtol=1e-5)
  with pytest.raises(ValueError, match="log_prob"):
    imit.reward(state, t, PolicyContext())


def _separable(seed, n):
  return _batch(seed, n), _batch(seed + 100, n, shift=1.5)


def test_gail_learns_to_separate_and_rewards_expert_like_samples():
  # disc.bounded (default True) is SWIL's: the GAIL discriminator ignores it, so its
  # reward gap can exceed the 1.0 a tanh-bounded logit would allow
  cfg = _cfg(disc=DiscConfig(hidden=(16,), batch_size=64, learning_rate=3e-3))
  assert cfg.disc.bounded
  imit = baselines.make_gail(cfg, O, A)
  state = imit.init(jax.random.key(0), None)
  update = jax.jit(lambda s, p, e, k: imit.update(s, p, e, k, PolicyContext()))
  for i in range(200):
    policy, expert = _separable(i, 64)
    state, m = update(state, policy, expert, jax.random.key(i))
  assert float(m["disc_accuracy"]) > 0.9
  policy, expert = _separable(1000, 64)
  reward = jax.jit(lambda s, t: imit.reward(s, t, PolicyContext()))
  r_p, r_e = reward(state, policy), reward(state, expert)
  assert float(jnp.mean(r_e)) > float(jnp.mean(r_p)) + 1.0


def test_gail_sn_power_iteration_tracks_the_top_singular_value():
  cfg = _cfg(disc=DiscConfig(hidden=(16, 16), batch_size=64, learning_rate=1e-3))
  imit = baselines.make_gail_sn(cfg, O, A)
  plain = baselines.make_gail(cfg, O, A)
  assert "batch_stats" not in plain.init(jax.random.key(0), None).variables
  state = imit.init(jax.random.key(0), None)
  update = jax.jit(lambda s, p, e, k: imit.update(s, p, e, k, PolicyContext()))
  for i in range(150):
    policy, expert = _separable(i, 64)
    state, _ = update(state, policy, expert, jax.random.key(i))
  stats, params = state.variables["batch_stats"], state.variables["params"]
  for layer in ("phi_0", "phi_1", "psi"):
    kernel = np.asarray(params[layer]["kernel"])
    sigma = float(stats[f"sn_{layer}"][f"{layer}/kernel/sigma"])
    np.testing.assert_allclose(sigma, np.linalg.svd(kernel, compute_uv=False)[0], rtol=0.03)
  # Each normalized layer has spectral norm ~1 and tanh is 1-Lipschitz, so the logit's
  # input gradient has norm <= ~1.
  logit = lambda x: projection.apply(
      projection.make_nets(dataclasses.replace(cfg.disc, spectral_norm=True),
                                        num_outputs=1), state.variables, x[None])[0, 0]
  x = jax.random.normal(jax.random.key(9), (256, O + A)) * 2
  norms = jnp.linalg.norm(jax.jit(jax.vmap(jax.grad(logit)))(x), axis=-1)
  assert float(jnp.max(norms)) <= 1.03


def test_baseline_config_errors_name_the_field():
  bad = dataclasses.replace(baselines.BaselineConfig(), dac_reward="tanh")

  class WithBaselines:
    def __init__(self, b):
      self.baselines = b

  with pytest.raises(ValueError, match="baselines.dac_reward"):
    baselines.baseline_config(WithBaselines(bad))
  with pytest.raises(ValueError, match="baselines.pwil_beta"):
    baselines.baseline_config(WithBaselines(baselines.BaselineConfig(pwil_beta=0.0)))
  with pytest.raises(ValueError, match="sac.discount"):
    baselines.make_dac(_cfg(sac=SACConfig(discount=1.0)), O, A)


# ----------------------------------------------------------------------------- PWIL


def _pwil_reference(expert, xs, dones, horizon, alpha=5.0, beta=5.0):
  """PWIL's greedy coupling with exact rational weights (Dadashi et al. 2020, Alg. 1).

  expert [N, d], xs [S, E, d] policy atoms, dones [S, E]; returns rewards [S, E].
  """
  expert = np.asarray(expert, np.float64)
  n, d = expert.shape
  std = expert.std(0)
  scale = np.where(std > 1e-8, std, 1.0)
  atoms = expert / scale
  num_envs = xs.shape[1]
  weights = [[Fraction(1, n)] * n for _ in range(num_envs)]
  out = np.zeros(dones.shape)
  for s in range(xs.shape[0]):
    for e in range(num_envs):
      x = np.asarray(xs[s, e], np.float64) / scale
      w, left, cost = weights[e], Fraction(1, horizon), 0.0
      while left > 0 and any(v > 0 for v in w):
        dist = np.linalg.norm(atoms - x, axis=1)
        j = min((k for k in range(n) if w[k] > 0), key=lambda k: (dist[k], k))
        if left >= w[j]:                      # the atom is used up
          cost += float(w[j]) * dist[j]
          left -= w[j]
          w[j] = Fraction(0)
        else:
          cost += float(left) * dist[j]
          w[j] -= left
          left = Fraction(0)
      out[s, e] = alpha * math.exp(-beta * horizon / math.sqrt(d) * cost)
      if dones[s, e]:
        weights[e] = [Fraction(1, n)] * n
  return out


def _pwil_run(n, horizon, steps, dones_term, dones_trunc, seed, num_envs=2):
  rng = np.random.default_rng(seed)
  cfg = TrainConfig(env=EnvConfig(episode_length=horizon), num_envs=num_envs,
                    reward=RewardConfig(space="sa"))
  imit = baselines.make_pwil(cfg, O, A)
  expert = _batch(seed, n)
  state = imit.init(jax.random.key(0), expert)
  observe = jax.jit(lambda s, t: imit.observe(s, t, PolicyContext()))
  xs, rewards = [], []
  for s in range(steps):
    t = Transition(
        observation=jnp.asarray(rng.normal(0, 1, (num_envs, O)), jnp.float32),
        action=jnp.asarray(rng.uniform(-1, 1, (num_envs, A)), jnp.float32),
        reward=jnp.zeros(num_envs), next_observation=jnp.zeros((num_envs, O)),
        termination=jnp.asarray(dones_term[s], jnp.float32),
        truncation=jnp.asarray(dones_trunc[s], jnp.float32))
    state, r = observe(state, t)
    xs.append(np.asarray(_np_features(t)))
    rewards.append(np.asarray(r))
  ref = _pwil_reference(_np_features(expert), np.stack(xs),
                        np.maximum(dones_term, dones_trunc), horizon)
  return np.stack(rewards), ref, state


@pytest.mark.parametrize("n,horizon", [(7, 5), (3, 5), (5, 5)])
def test_pwil_greedy_coupling_matches_exact_numpy_loop_with_episode_resets(n, horizon):
  steps = 13
  term = np.zeros((steps, 2))
  trunc = np.zeros((steps, 2))
  trunc[[4, 9], 0] = 1.0          # env 0: time limit every 5 steps
  term[2, 1] = 1.0                # env 1: falls at step 2, then 5-step episodes
  trunc[7, 1] = 1.0
  got, want, _ = _pwil_run(n, horizon, steps, term, trunc, seed=n)
  np.testing.assert_allclose(got, want, rtol=2e-5, atol=1e-9)
  assert np.std(want) > 0.01      # the rewards do vary


def test_pwil_state_holds_remaining_integer_weights():
  # N = 3 atoms (T units each), T = 5 steps (N units each): after 2 steps of env 0,
  # 2 N = 6 of the 3 T = 15 units are used; env 1 ended (truncation) and is full again.
  term = np.zeros((2, 2))
  trunc = np.array([[0.0, 0.0], [0.0, 1.0]])
  _, _, state = _pwil_run(3, 5, 2, term, trunc, seed=0)
  w = np.asarray(state.weights)
  assert w.dtype == np.int32
  assert w[0].sum() == 15 - 6 and np.all(w[1] == 5)


def test_pwil_reward_hand_computed():
  # d = 1 ("s", O = 1), expert atoms 0 and 2: std 1, weights 1/2 each; T = 2 steps of 1/2.
  cfg = TrainConfig(env=EnvConfig(episode_length=2), num_envs=1, reward=RewardConfig(space="s"))
  imit = baselines.make_pwil(cfg, 1, 1)
  one = lambda x, trunc=0.0: Transition(
      observation=jnp.asarray([[x]]), action=jnp.zeros((1, 1)), reward=jnp.zeros(1),
      next_observation=jnp.zeros((1, 1)), termination=jnp.zeros(1),
      truncation=jnp.asarray([trunc]))
  state = imit.init(jax.random.key(0), Transition(
      observation=jnp.asarray([[0.0], [2.0]]), action=jnp.zeros((2, 1)), reward=jnp.zeros(2),
      next_observation=jnp.zeros((2, 1)), termination=jnp.zeros(2), truncation=jnp.zeros(2)))
  # Step 1 at x = 0 takes atom 0 whole: cost 0, reward alpha = 5.
  state, r1 = imit.observe(state, one(0.0), PolicyContext())
  # Step 2 at x = 0 must go to atom 2: cost = 1/2 * 2 = 1, reward 5 exp(-5 * 2 / 1 * 1).
  state, r2 = imit.observe(state, one(0.0, trunc=1.0), PolicyContext())
  # The episode ended: weights are full again.
  state, r3 = imit.observe(state, one(0.0), PolicyContext())
  np.testing.assert_allclose([r1[0], r2[0], r3[0]], [5.0, 5 * math.exp(-10.0), 5.0], rtol=1e-5)
  assert imit.relabel is False and imit.uses_updates is False


def test_pairwise_distances_vs_numpy():
  rng = np.random.default_rng(0)
  x, y = rng.normal(size=(5, 4)), rng.normal(size=(7, 4))
  want = np.linalg.norm(x[:, None] - y[None], axis=-1)
  np.testing.assert_allclose(baselines.pairwise_distances(jnp.asarray(x), jnp.asarray(y)),
                             want, rtol=1e-5, atol=1e-5)


# ----------------------------------------------------------------------------- trainer


@pytest.mark.slow
@pytest.mark.parametrize("algo", ["gail", "gail-sn", "dac", "airl", "pwil"])
def test_baseline_trains_inverted_pendulum_with_finite_metrics(algo, pendulum_demos):
  from swil_jax import train
  cfg = TrainConfig(
      env=EnvConfig(name="inverted_pendulum", backend="positional", episode_length=200),
      algo=algo, demos=pendulum_demos, num_demos=4, num_envs=4, total_steps=2256,
      learning_starts=256, log_every=500, eval_every=1000, checkpoint_every=1000,
      eval_episodes=2, buffer_size=4000, sac=SACConfig(batch_size=64),
      disc=DiscConfig(batch_size=64), reward=RewardConfig(num_atoms=64))
  r = train.train(cfg, seeds=1)
  assert len(r.metrics) == 4
  for m in r.metrics:
    for k, v in m.items():
      assert np.all(np.isfinite(v)), (algo, k)
  last = r.metrics[-1]
  if algo == "pwil":
    assert 0.0 <= last["reward_min"] and last["reward_max"] <= 5.0
  else:
    assert "disc_loss" in last and "disc_accuracy" in last
  assert np.all(np.isfinite(r.eval_returns)) and r.eval_returns.shape == (1, 2)


def test_swil_reward_offset_adds_a_constant_per_step():
  """reward.offset (the survival bonus) shifts every SWIL reward by exactly itself,
  before and after the projection net and atoms exist."""
  cfg = _cfg(reward=RewardConfig(num_atoms=8), disc=DiscConfig(hidden=(8,), batch_size=8))
  plain = algorithms.make_reward("swil", cfg, O, A)
  shifted = algorithms.make_reward("swil", dataclasses.replace(
      cfg, reward=RewardConfig(num_atoms=8, offset=0.25)), O, A)
  expert = _batch(5, 32, shift=1.0)
  state = plain.init(jax.random.key(0), expert)
  t = _batch(6, 16)
  # jitted (the two states have the same shapes: one compilation per function instead of
  # one per operation of each eager call)
  plain_reward = jax.jit(lambda s, t: plain.reward(s, t, PolicyContext()))
  shifted_reward = jax.jit(lambda s, t: shifted.reward(s, t, PolicyContext()))
  np.testing.assert_allclose(shifted_reward(state, t),
                             np.asarray(plain_reward(state, t)) + 0.25, rtol=0, atol=1e-6)
  state, _ = jax.jit(lambda s, p, e, k: plain.update(s, p, e, k, PolicyContext()))(
      state, _batch(7, 8), _batch(8, 8, shift=1.0), jax.random.key(1))
  base = np.asarray(plain_reward(state, t))
  assert np.std(base) > 0   # real atom-replacement rewards, not a constant
  np.testing.assert_allclose(shifted_reward(state, t), base + 0.25, rtol=0, atol=1e-6)

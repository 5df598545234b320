"""The authors' pipeline choices as options: each against hand or NumPy values.

reward.rule (nearest / right neighbour), reward.atom_weight (unit / 1/n), disc.bounded
(tanh head), disc.expert_label (BCE orientation), sac.alpha_lr None (tied to q_lr),
sac.policy_delay, reward.relabel False (reward stored at collection) and
reward.absorbing (DAC's absorbing states for SWIL).
"""
import itertools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from swil_jax import sac
from swil_jax import config as config_lib
from swil_jax import presets
from swil_jax.rewards import projection, spaces, swil
from swil_jax.rewards import sliced_wasserstein as R
from swil_jax.config import DiscConfig, RewardConfig, SACConfig, TrainConfig
from swil_jax.rewards.interface import PolicyContext
from swil_jax.types import Transition
from tests.test_reward import np_w2sq, random_case

REWARD = jax.jit(R.atom_replacement_reward,
                 static_argnames=("normalize", "scale", "method", "rule"))
REPLACE = jax.jit(R.replace_atoms, static_argnames=(
    "per_slice", "sequential", "normalize", "scale", "method", "rule"))


# ----------------------------------------------------------------------------- reward.rule

def np_replace_right(atoms, x):
  """Replaces the first atom >= x (the largest atom if none is) and re-sorts."""
  atoms = np.array(atoms, float)
  j = min(int(np.searchsorted(atoms, x, side="left")), len(atoms) - 1)
  out = atoms.copy()
  out[j] = x
  return np.sort(out)


def np_reward_right(policy, expert, samples, normalize=False):
  n = policy.shape[1]
  out = []
  for x in np.asarray(samples):
    change = [np_w2sq(np_replace_right(policy[k], x[k]), expert[k])
              - np_w2sq(policy[k], expert[k]) for k in range(len(x))]
    out.append(-np.mean(change) * (1.0 if normalize else n))
  return np.array(out)


def test_right_rule_hand_computed(x64):
  # Policy atoms [0, 1, 2] lie above the expert's [-1, 0, 1].
  policy, expert = jnp.array([[0.0, 1.0, 2.0]]), jnp.array([[-1.0, 0.0, 1.0]])
  x = jnp.array([[0.4], [0.6], [5.0]])
  # right: x=0.4 -> atom 1 (e=0): -(0.16 - 1) = 0.84; x=0.6 -> atom 1: -(0.36 - 1) = 0.64;
  #        x=5 (above all) -> atom 2 (e=1): -(16 - 1) = -15.
  np.testing.assert_allclose(REWARD(policy, expert, x, rule="right"), [0.84, 0.64, -15.0],
                             rtol=1e-12)
  # nearest: x=0.4 -> atom 0 (e=-1): -(1.96 - 1) = -0.96; x=0.6 -> atom 1 as above.
  np.testing.assert_allclose(REWARD(policy, expert, x, rule="nearest"), [-0.96, 0.64, -15.0],
                             rtol=1e-12)
  # atom_weight 1/n: divided by n = 3.
  np.testing.assert_allclose(REWARD(policy, expert, x, rule="right", normalize=True),
                             np.array([0.84, 0.64, -15.0]) / 3, rtol=1e-12)


def test_right_rule_bias_sign_follows_orientation(x64):
  """With the policy atoms above the expert's, every sample inside their range gets a
  reward >= 0 under "right" (the authors' built-in bonus); mirrored, <= 0."""
  rng = np.random.default_rng(3)
  policy = np.sort(rng.uniform(0.0, 1.0, (2, 50)), axis=1)
  expert = np.sort(rng.uniform(-1.0, -0.2, (2, 50)), axis=1)
  x = rng.uniform(policy[:, 0].max(), policy[:, -1].min(), (200, 2))
  above = np.asarray(REWARD(policy, expert, x, rule="right"))
  assert above.min() >= 0.0 and above.mean() > 0.0
  below = np.asarray(REWARD(-policy[:, ::-1], -expert[:, ::-1], -x, rule="right"))
  assert below.mean() < 0.0


@pytest.mark.parametrize("n,m", [(1, 1), (5, 5), (8, 8), (6, 9), (9, 4)])
def test_right_rule_matches_brute_force(x64, n, m):
  rng = np.random.default_rng(500 + 10 * n + m)
  for kind, _ in itertools.product(["normal", "ties", "outside"], range(4)):
    policy, expert, samples = random_case(rng, 3, n, m, 4, kind)
    want = np_reward_right(policy, expert, samples)
    tol = 1e-12 * (1 + np.abs(want).max())
    np.testing.assert_allclose(REWARD(policy, expert, samples, rule="right"), want,
                               rtol=1e-6, atol=tol, err_msg=f"{kind} n={n} m={m}")
    np.testing.assert_allclose(REWARD(policy, expert, samples, rule="right", normalize=True),
                               want / n, rtol=1e-6, atol=tol)


def test_right_rule_replacement_matches_numpy_loop(x64):
  rng = np.random.default_rng(7)
  policy, expert, samples = random_case(rng, 3, 9, 9, 30, "normal")
  atoms, rep = REPLACE(policy, expert, samples, rule="right")
  want = np.array(policy, float)
  rewards = []
  for x in samples:
    new = np.stack([np_replace_right(want[k], x[k]) for k in range(3)])
    change = np.array([np_w2sq(new[k], expert[k]) - np_w2sq(want[k], expert[k])
                       for k in range(3)])
    want = np.where((change < 0)[:, None], new, want)
    rewards.append(-9 * change.mean())
  np.testing.assert_allclose(atoms, want, rtol=1e-12)
  np.testing.assert_allclose(rep.reward, rewards, rtol=1e-6, atol=1e-10)
  # parallel semantics keeps the atoms sorted too
  atoms_p, _ = REPLACE(policy, expert, samples, rule="right", sequential=False)
  np.testing.assert_array_equal(atoms_p, np.sort(atoms_p, axis=1))


def test_unknown_rule_raises():
  with pytest.raises(ValueError, match="rule must be one of"):
    R.nearest_atom(jnp.zeros((1, 3)), jnp.zeros((1, 1)), rule="left")


# ----------------------------------------------------------------------------- disc

def test_bounded_head_is_tanh_of_the_linear_head():
  x = jax.random.normal(jax.random.key(0), (64, 7)) * 10.0
  plain = projection.make_nets(DiscConfig(num_slices=3, bounded=False))
  bounded = projection.make_nets(DiscConfig(num_slices=3, bounded=True))
  state = projection.init(plain, jax.random.key(1), 7)
  out = projection.apply(bounded, state.variables, x)
  np.testing.assert_allclose(out, np.tanh(projection.apply(plain, state.variables, x)),
                             rtol=1e-6, atol=1e-6)
  assert float(jnp.max(jnp.abs(out))) <= 1.0


def test_bce_orientation_hand_computed():
  # sigmoid BCE(logit l, label y) = softplus(l) - y l.
  sp = lambda v: np.log1p(np.exp(v))
  lp, le = jnp.array([[2.0]]), jnp.array([[-1.0]])
  paper = 0.5 * ((sp(-1.0) + 1.0) + sp(2.0))            # expert 1, policy 0
  authors = 0.5 * (sp(-1.0) + (sp(2.0) - 2.0))          # expert 0, policy 1
  np.testing.assert_allclose(projection.bce_loss(lp, le), paper, rtol=1e-6)
  np.testing.assert_allclose(projection.bce_loss(lp, le, expert_label=0.0), authors,
                             rtol=1e-6)


def test_label_smoothing_hand_computed():
  # Targets y (1 - eps) + eps/2; sigmoid BCE(l, t) = softplus(l) - t l.
  sp = lambda v: np.log1p(np.exp(v))
  lp, le, eps = jnp.array([[2.0]]), jnp.array([[-1.0]]), 0.6
  t_e, t_p = 0.3, 0.7                       # expert 0, policy 1: 0 + eps/2, 1 - eps/2
  want = 0.5 * ((sp(-1.0) + t_e * 1.0) + (sp(2.0) - t_p * 2.0))
  np.testing.assert_allclose(
      projection.bce_loss(lp, le, expert_label=0.0, label_smoothing=eps), want, rtol=1e-6)
  # A separated pair's loss is smallest at the logits -+log((2 - eps) / eps).
  grid = jnp.linspace(-3.0, 3.0, 60001)
  loss = jax.vmap(lambda l: projection.bce_loss(l[None, None], -l[None, None],
                                                expert_label=0.0, label_smoothing=eps))(grid)
  np.testing.assert_allclose(float(grid[jnp.argmin(loss)]), np.log((2 - eps) / eps),
                             atol=1e-3)


def test_label_smoothing_keeps_the_bounded_projection_off_its_bounds():
  """Two overlapping clouds, bounded head, the default learning rate, 1000 updates: plain
  BCE without spectral norm drives g into the tanh's flat ends (measured: 91% of policy
  samples above 0.99, where the reward stops varying with x); with eps = 0.6 the loss's
  minimum is at logit log(1.4 / 0.6) = 0.85 and no sample gets past 0.99 (measured: mean
  0.81); spectral norm (the default) bounds g's slope, and far fewer get there (measured:
  18%)."""
  xp = jax.random.normal(jax.random.key(1), (256, 4)) + 1.0
  xe = jax.random.normal(jax.random.key(2), (256, 4)) - 1.0
  out = {}
  for eps, sn in ((0.0, False), (0.6, False), (0.0, True)):
    cfg = DiscConfig(num_slices=1, loss="bce", expert_label=0, bounded=True,
                     label_smoothing=eps, spectral_norm=sn)
    nets = projection.make_nets(cfg)
    body = lambda s, k: (projection.update(nets, s, xp, xe, k, cfg)[0], None)
    run = jax.jit(lambda s: jax.lax.scan(body, s, jax.random.split(jax.random.key(3), 1000))[0])
    state = run(projection.init(nets, jax.random.key(0), 4))
    out[eps, sn] = np.asarray(projection.apply(nets, state.variables, xp))
  assert np.mean(out[0.0, False] > 0.99) > 0.8
  assert (np.max(np.abs(out[0.6, False])) < 0.99
          and 0.75 < np.mean(out[0.6, False]) < np.log(1.4 / 0.6))
  assert np.mean(out[0.0, True] > 0.99) < 0.3
  assert DiscConfig().spectral_norm   # the default


def test_authors_orientation_puts_policy_atoms_above_expert():
  """A few BCE steps with expert_label 0 and a bounded head separate the projections:
  policy near +1, expert near -1 (the configuration the right rule's bonus needs)."""
  cfg = DiscConfig(num_slices=1, loss="bce", expert_label=0, bounded=True,
                   learning_rate=1e-2)
  nets = projection.make_nets(cfg)
  state = projection.init(nets, jax.random.key(0), 4)
  xp = jax.random.normal(jax.random.key(1), (128, 4)) + 2.0
  xe = jax.random.normal(jax.random.key(2), (128, 4)) - 2.0
  step = jax.jit(lambda s, k: projection.update(nets, s, xp, xe, k, cfg)[0])
  for i in range(100):
    state = step(state, jax.random.key(i))
  p, e = projection.apply(nets, state.variables, xp), projection.apply(nets, state.variables, xe)
  assert float(jnp.mean(p)) > 0.5 and float(jnp.mean(e)) < -0.5


# ----------------------------------------------------------------------------- SAC

def _batch(key, b=32, o=3, a=2):
  k = jax.random.split(key, 4)
  return Transition(observation=jax.random.normal(k[0], (b, o)),
                    action=jnp.tanh(jax.random.normal(k[1], (b, a))),
                    reward=jax.random.normal(k[2], (b,)),
                    next_observation=jax.random.normal(k[3], (b, o)),
                    termination=jnp.zeros((b,)), truncation=jnp.zeros((b,)))


_SAC_RUNS = {}   # cfg -> the states of its longest run so far: tests share one compile


def _sac_steps(cfg, steps):
  """The states of `steps` jitted SAC updates from one init (state 0 first); a run of a
  config already run is its first states, extended where needed."""
  if cfg not in _SAC_RUNS:
    nets = sac.make_networks(3, 2, cfg)
    upd = jax.jit(lambda s, b, k: sac.update(nets, s, b, k, cfg)[0])
    _SAC_RUNS[cfg] = (upd, [sac.init(nets, jax.random.key(0), cfg)])
  upd, states = _SAC_RUNS[cfg]
  for i in range(len(states) - 1, steps):
    states.append(upd(states[-1], _batch(jax.random.key(10 + i)), jax.random.key(100 + i)))
  return states[:steps + 1]


def test_alpha_lr_none_is_tied_to_q_lr():
  tied = _sac_steps(SACConfig(alpha_lr=None, q_lr=1e-3), 3)
  explicit = _sac_steps(SACConfig(alpha_lr=1e-3, q_lr=1e-3), 3)
  untied = _sac_steps(SACConfig(alpha_lr=3e-4, q_lr=1e-3), 1)
  assert [float(s.log_alpha) for s in tied] == [float(s.log_alpha) for s in explicit]
  # Adam's first step moves log alpha by lr (init_alpha 1: log alpha 0).
  np.testing.assert_allclose(abs(float(tied[1].log_alpha)), 1e-3, rtol=1e-3)
  np.testing.assert_allclose(abs(float(untied[1].log_alpha)), 3e-4, rtol=1e-3)
  # the default is tied
  assert SACConfig().alpha_lr is None


def test_policy_delay_steps_actor_every_kth_update():
  s = _sac_steps(SACConfig(policy_delay=2), 4)
  same = lambda a, b: all(bool(jnp.array_equal(x, y)) for x, y in
                          zip(jax.tree.leaves(a), jax.tree.leaves(b)))
  # updates 0 and 2 step the actor and alpha; 1 and 3 keep them; the critic always steps.
  for i in range(4):
    moved = not same(s[i + 1].policy_params, s[i].policy_params)
    assert moved == (i % 2 == 0), i
    assert (float(s[i + 1].log_alpha) != float(s[i].log_alpha)) == (i % 2 == 0)
    assert not same(s[i + 1].q_params, s[i].q_params)
  # policy_delay 1 is the plain SAC step
  one = _sac_steps(SACConfig(policy_delay=1), 2)
  assert not same(one[2].policy_params, one[1].policy_params)


def test_static_actor_schedule_equals_the_run_time_one():
  """actor_step True/False (the learner's static schedule when G % policy_delay == 0)
  takes the same steps as actor_step None (decided from state.steps): the critic-only
  update leaves the actor, alpha and their optimizer states exactly as they were, and
  the parameters agree to float32 rounding (the programs fuse differently)."""
  cfg = SACConfig(policy_delay=2)
  nets = sac.make_networks(O, A, cfg)
  state = sac.init(nets, jax.random.key(0), cfg)
  runtime = _sac_steps(cfg, 4)
  upd = jax.jit(lambda s, b, k, actor_step: sac.update(nets, s, b, k, cfg,
                                                       actor_step=actor_step)[0],
                static_argnums=3)
  static = [state]
  for i in range(4):
    static.append(upd(static[-1], _batch(jax.random.key(10 + i)), jax.random.key(100 + i),
                      i % 2 == 0))
  for i in (1, 3):   # critic-only: the actor's side untouched, bit for bit
    for part in ("policy_params", "policy_opt_state", "log_alpha", "alpha_opt_state"):
      for x, y in zip(jax.tree.leaves(getattr(static[i + 1], part)),
                      jax.tree.leaves(getattr(static[i], part))):
        assert jnp.array_equal(x, y), (i, part)
  for a, b in zip(jax.tree.leaves(static[-1]), jax.tree.leaves(runtime[-1])):
    np.testing.assert_allclose(np.asarray(a, np.float64), np.asarray(b, np.float64),
                               rtol=1e-5, atol=1e-6)
  assert int(static[-1].steps) == 4
  _, m = jax.eval_shape(lambda s, b, k: sac.update(nets, s, b, k, cfg, actor_step=False),
                        state, _batch(jax.random.key(3)), jax.random.key(4))
  assert "policy_loss" not in m and "q_loss" in m
  with pytest.raises(ValueError, match="policy_delay 1"):
    sac.update(nets, state, _batch(jax.random.key(3)), jax.random.key(4),
               SACConfig(policy_delay=1), actor_step=False)


# ----------------------------------------------------------------------------- SWIL: stored reward, absorbing

O, A = 3, 2


def make_transitions(key, b, term_every=0):
  t = _batch(key, b, O, A)
  if term_every:
    t = t._replace(termination=(jnp.arange(b) % term_every == 0).astype(jnp.float32))
  return t


# The projection net of these tests: the max-SW loss on 4 unbounded slices (as in the
# max-sw preset, which has 10); the reward's options are each test's.
# (no spectral norm: the hand-computed values below read an unnormalized projection net)
_DISC = DiscConfig(num_slices=4, batch_size=32, loss="max_sw", expert_label=1, bounded=False,
                   spectral_norm=False)


def _swil(**reward_kw):
  reward_kw = {"rule": "nearest", "relabel": True, **reward_kw}
  cfg = TrainConfig(disc=_DISC,
                    reward=RewardConfig(num_atoms=32, standardize=False, **reward_kw))
  imit = swil.make_swil(cfg, O, A)
  state = imit.init(jax.random.key(0), make_transitions(jax.random.key(1), 32))
  state, _ = imit.update(state, make_transitions(jax.random.key(2), 32, 3),
                         make_transitions(jax.random.key(3), 32), jax.random.key(4), PolicyContext())
  return cfg, imit, state


def test_stored_reward_is_the_reward_at_collection():
  _, imit, state = _swil(relabel=False, rule="right", atom_weight="1/n")
  assert imit.relabel is False
  fresh = make_transitions(jax.random.key(5), 16)
  _, stored = imit.observe(state, fresh, PolicyContext())
  np.testing.assert_allclose(stored, imit.reward(state, fresh, PolicyContext()), rtol=1e-6)
  assert not np.allclose(stored, fresh.reward)
  # relabelled at sample time: observe passes the env reward through
  _, imit_r, state_r = _swil(relabel=True)
  assert imit_r.relabel is True
  np.testing.assert_array_equal(imit_r.observe(state_r, fresh, PolicyContext())[1], fresh.reward)


def test_stored_reward_with_replacement_is_the_online_reward():
  _, imit, state = _swil(relabel=False, replace_atoms=True)
  fresh = make_transitions(jax.random.key(6), 8)
  new_state, stored = imit.observe(state, fresh, PolicyContext())
  x = swil.features(fresh, "sa")
  proj = jax.vmap(lambda v: projection.apply(
      projection.make_nets(_DISC), v, x))(state.snapshots)
  _, rep = R.cache_replace_atoms(state.cache, proj)
  np.testing.assert_allclose(stored, rep.reward, rtol=1e-5)
  assert not np.array_equal(new_state.cache.policy, state.cache.policy)


def test_mix_absorbing_no_termination_is_a_permutation():
  x = jnp.arange(20.0).reshape(10, 2)
  out = spaces.mix_absorbing(x, jnp.zeros(10), jnp.array([-1.0, -1.0]), jax.random.key(0))
  np.testing.assert_array_equal(np.sort(out[:, 0]), np.asarray(x[:, 0]))


def test_mix_absorbing_draws_uniformly_from_the_augmented_multiset():
  n = 8
  x = jnp.arange(2.0 * n).reshape(n, 2)
  term = (jnp.arange(n) < 4).astype(jnp.float32)      # 4 terminations -> pool of 12
  x_abs = jnp.array([-1.0, -1.0])
  draws = jax.vmap(lambda k: spaces.mix_absorbing(x, term, x_abs, k))(
      jax.random.split(jax.random.key(1), 4000))
  is_abs = np.all(np.asarray(draws) == -1.0, axis=-1)
  n_abs = is_abs.sum(axis=1)
  assert n_abs.max() <= 4 and n_abs.min() >= 0
  # hypergeometric: 8 draws from 8 real + 4 absorbing -> mean 8 * 4 / 12
  np.testing.assert_allclose(n_abs.mean(), 8 * 4 / 12, rtol=0.03)
  # every real row appears at most once per draw
  real = np.asarray(draws)[~is_abs][:, 0]
  assert set(real.tolist()) <= set(np.asarray(x[:, 0]).tolist())


def test_absorbing_reward_adds_the_discounted_tail():
  cfg, imit, state = _swil(absorbing=True)
  batch = make_transitions(jax.random.key(7), 12, term_every=4)
  got = imit.reward(state, batch, PolicyContext())
  nets = projection.make_nets(cfg.disc)
  x = jnp.concatenate([spaces.with_absorbing_indicator(swil.features(batch, "sa")),
                       spaces.absorbing_features(O, A, "sa")[None]])
  proj = jax.vmap(lambda v: projection.apply(nets, v, x))(state.snapshots)
  r = np.asarray(R.cache_reward(state.cache, proj))
  want = r[:-1] + np.asarray(batch.termination) * (0.99 / 0.01) * r[-1]
  np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-6)
  assert np.any(batch.termination) and abs(r[-1]) > 1e-4


def test_absorbing_state_is_learned_as_non_expert():
  """g is trained on the policy batch mixed with absorbing self-loops (terminations in
  the policy batch, none in the expert's): a few BCE steps push the absorbing loop to
  the policy side, beyond the policy atoms, so its reward against the real-transition
  atoms is negative and a terminal step is worth less than the same step not terminal.
  (Unbounded head: with `bounded` the tanh saturates within tens of steps here and the
  absorbing loop lands ON the largest policy atoms, where its reward is 0.)"""
  cfg = TrainConfig(disc=DiscConfig(num_slices=1, batch_size=64, loss="bce", expert_label=0,
                                    bounded=False, learning_rate=3e-3, spectral_norm=False),
                    reward=RewardConfig(num_atoms=64, standardize=False, absorbing=True,
                                        rule="right", atom_weight="1/n", relabel=True))
  imit = swil.make_swil(cfg, O, A)
  state = imit.init(jax.random.key(0), make_transitions(jax.random.key(1), 64))
  policy = make_transitions(jax.random.key(2), 64, term_every=2)
  expert = make_transitions(jax.random.key(3), 64)._replace(
      observation=make_transitions(jax.random.key(3), 64).observation + 1.0)
  step = jax.jit(lambda s, k: imit.update(s, policy, expert, k, PolicyContext())[0])
  for i in range(40):
    state = step(state, jax.random.key(10 + i))
  nets = projection.make_nets(cfg.disc)
  v = jax.tree.map(lambda x: x[0], state.snapshots)
  p_abs = float(projection.apply(nets, v, spaces.absorbing_features(O, A, "sa")[None])[0, 0])
  assert p_abs > float(jnp.max(state.cache.policy[0]))   # beyond the policy atoms
  t = make_transitions(jax.random.key(4), 4)
  reward = jax.jit(lambda s, t: imit.reward(s, t, PolicyContext()))
  r_live = reward(state, t)
  r_term = reward(state, t._replace(termination=jnp.ones(4)))
  assert np.all(np.asarray(r_term) < np.asarray(r_live))


def test_transport_form_hand_computed(x64):
  policy, expert = jnp.array([[0.0, 1.0, 2.0]]), jnp.array([[-1.0, 0.0, 1.0]])
  x = jnp.array([[0.4], [0.6], [5.0]])
  # nearest: 0.4 -> rank 0 (e=-1): -(1.4)^2; 0.6 -> rank 1 (e=0): -0.36; 5 -> rank 2: -16.
  got = R.atom_replacement_reward(policy, expert, x, form="transport")
  np.testing.assert_allclose(got, [-1.96, -0.36, -16.0], rtol=1e-12)
  # right: 0.4 -> rank 1 (e=0): -0.16.
  got = R.atom_replacement_reward(policy, expert, x, form="transport", rule="right",
                                  normalize=True)
  np.testing.assert_allclose(got, np.array([-0.16, -0.36, -16.0]) / 3, rtol=1e-12)
  with pytest.raises(ValueError, match="form must be one of"):
    R.atom_replacement_reward(policy, expert, x, form="w1")


# ----------------------------------------------------------------------------- reward.form potential

def test_potential_form_hand_computed(x64):
  # One atom a = 1, expert e = -1: phi(x) = (x + 1)^2 - 4, reward = phi(a) - phi(x) = 4 - (x+1)^2.
  got = R.atom_replacement_reward(jnp.array([[1.0]]), jnp.array([[-1.0]]),
                                  jnp.array([[1.0], [0.0], [-1.0], [3.0]]), form="potential")
  np.testing.assert_allclose(got, [0.0, 3.0, 4.0, -12.0], rtol=1e-12)
  # a = [0, 2], e = [-1, -1]: phi(x) = x^2 + 2x on [0, 2] (T = -1), phi(a) = [0, 8].
  # x = 1: phi = 3 -> reward 5; x = -2 (left, T = e_0 = -1): phi = 1 - 1 = 0 -> 8;
  # x = 3 (right): phi = 8 + 16 - 9 = 15 -> -7. Two slices average; the second is the
  # mirror image (a = [-2, 0], e = [1, 1]) at -x, so it gives the same values.
  policy = jnp.array([[0.0, 2.0], [-2.0, 0.0]])
  expert = jnp.array([[-1.0, -1.0], [1.0, 1.0]])
  x = jnp.array([[1.0, -1.0], [-2.0, 2.0], [3.0, -3.0], [0.5, -0.5]])
  got = R.atom_replacement_reward(policy, expert, x, form="potential")
  np.testing.assert_allclose(got, [5.0, 8.0, -7.0, 8.0 - 1.25], rtol=1e-12)
  got = R.atom_replacement_reward(policy, expert, x, form="potential", normalize=True,
                                  scale=2.0)
  np.testing.assert_allclose(got, np.array([5.0, 8.0, -7.0, 6.75]) * 2 / 2, rtol=1e-12)


def test_potential_is_the_first_variation_of_w2_pot(x64):
  """d/de W2^2((1 - e) p + e delta_x, q) at e -> 0 equals phi(x) - E_p[phi] (POT's exact
  1-D W2 with weights; the residual is the discretization of T between n = 1000 atoms)."""
  ot = pytest.importorskip("ot")
  rng = np.random.default_rng(0)
  n = 1000
  a, e = np.sort(rng.normal(1.0, 0.5, n)), np.sort(rng.normal(-1.0, 1.2, n))
  xs = np.linspace(-4.0, 4.0, 17)
  phi, phi_atoms = R.kantorovich_potential(jnp.array(a)[None], jnp.array(e)[None],
                                           jnp.array(xs)[None])
  pred = np.asarray(phi[0]) - np.asarray(phi_atoms[0]).mean()
  w = np.full(n, 1.0 / n)
  base = ot.emd2_1d(a, e, w, w, metric="sqeuclidean")
  eps = 1e-5
  fd = np.array([(ot.emd2_1d(np.append(a, x), e, np.append(w * (1 - eps), eps), w,
                             metric="sqeuclidean") - base) / eps for x in xs])
  assert np.max(np.abs(fd - pred)) < 0.01 * np.max(np.abs(pred)), np.c_[xs, fd, pred]
  # and its slope is 2 (x - T(x)), T the linear interpolation of the matched atoms (and
  # constant outside them): phi(x) - phi(x0) against a fine trapezoid integral.
  xf = np.linspace(-3.0, 3.0, 30001)
  phi_f = np.asarray(R.kantorovich_potential(jnp.array(a)[None], jnp.array(e)[None],
                                             jnp.array(xf)[None])[0][0])
  g = 2 * (xf - np.interp(xf, a, e))
  integral = np.concatenate([[0.0], np.cumsum((g[1:] + g[:-1]) / 2 * np.diff(xf))])
  np.testing.assert_allclose(phi_f - phi_f[0], integral, atol=1e-4)


def test_potential_grows_toward_the_expert_where_transport_does_not(x64):
  """Policy narrow at +1, expert wide at -1: across the policy's support the potential
  reward rises toward the expert; the rank-matched transport reward falls (the lowest
  policy sample is matched to the farthest expert quantile)."""
  rng = np.random.default_rng(1)
  policy = jnp.array(np.sort(rng.normal(1.0, 0.1, 256)))[None]
  expert = jnp.array(np.sort(rng.normal(-1.0, 1.0, 256)))[None]
  x = jnp.linspace(0.8, 1.2, 9)[:, None]
  pot = np.asarray(R.atom_replacement_reward(policy, expert, x, form="potential"))
  tra = np.asarray(R.atom_replacement_reward(policy, expert, x, form="transport"))
  assert np.all(np.diff(pot) < 0) and pot[-1] > -0.5   # ~0 at the worst policy atoms
  assert tra[0] < tra[-1]


@pytest.mark.parametrize("over, message", [
    ({"reward": {"rule": "left"}}, "unknown reward.rule 'left'; valid: nearest, right"),
    ({"reward": {"atom_weight": "2/n"}}, "unknown reward.atom_weight '2/n'"),
    ({"reward": {"form": "w1"}}, "unknown reward.form 'w1'"),
    ({"disc": {"expert_label": 2}}, "disc.expert_label must be 0 or 1"),
    ({"sac": {"policy_delay": 0}}, "sac.policy_delay must be a positive integer"),
    ({"sac": {"alpha_lr": -1.0}}, "sac.alpha_lr must be a positive number"),
    ({"reward": {"absorbing": True}, "sac": {"discount": 1.0}}, "reward.absorbing needs"),
    ({"disc": {"label_smoothing": 0.95}}, "disc.label_smoothing must be in "),
    ({"disc": {"label_smoothing": 0.5, "loss": "max_sw"}},
     "smooths the bce loss's targets; disc.loss 'max_sw' has none"),
])
def test_bad_option_values_are_refused_before_compiling(over, message):
  from swil_jax import train
  with pytest.raises(config_lib.ConfigError, match=message.replace("(", r"\(")):
    train.validate(config_lib.config_from_dict(over))


def test_authors_preset_and_alpha_lr_none_from_json():
  cfg = config_lib.config_from_dict(presets.PRESETS["authors"])
  assert (cfg.disc.loss, cfg.disc.expert_label, cfg.disc.bounded, cfg.disc.num_slices,
          cfg.disc.spectral_norm) == ("bce", 0, True, 1, False)
  # the defaults differ from the authors' code in these two (docs/imitation_check.md)
  defaults = config_lib.TrainConfig()
  assert (defaults.reward.relabel, defaults.disc.spectral_norm) == (True, True)
  for name in ("probe", "max-sw"):   # presets that keep their own projection net
    assert config_lib.config_from_dict(presets.PRESETS[name]).disc.spectral_norm is False
  assert (cfg.reward.rule, cfg.reward.atom_weight, cfg.reward.relabel,
          cfg.reward.standardize) == ("right", "1/n", False, False)
  assert cfg.sac.alpha_lr is None and cfg.sac.policy_delay == 2 and cfg.utd_ratio == 1.0
  # a stored config.json round-trips None
  import json, dataclasses as dc
  again = config_lib.config_from_dict(json.loads(json.dumps(dc.asdict(cfg))))
  assert again == cfg


# ----------------------------------------------------------------------------- reward.normalize_features

def test_demo_feature_norm_is_numpy_mean_and_std_with_constant_features_unscaled():
  x = np.random.default_rng(0).normal(3.0, 5.0, (64, 4)).astype(np.float32)
  x[:, 2] = 7.0                                              # the demos hold it constant
  mu, sigma = swil.demo_feature_norm(jnp.asarray(x))
  np.testing.assert_allclose(mu, x.mean(0), rtol=1e-5)
  np.testing.assert_allclose(sigma, np.where(np.arange(4) == 2, 1.0, x.std(0)), rtol=1e-5)


def test_normalized_features_equal_the_plain_reward_on_standardized_transitions():
  """g seeing (x - mu) / sigma is the plain pipeline fed transitions standardized by the
  demos' feature statistics: the same projection update, atoms and reward."""
  def shifted(t):   # features far from unit scale, as halfcheetah's velocities are
    return t._replace(observation=t.observation * 20.0 + 5.0, action=t.action * 0.1,
                      next_observation=t.next_observation * 20.0 + 5.0)

  expert, policy, fresh = (shifted(make_transitions(jax.random.key(k), 32)) for k in (1, 2, 5))
  x = np.concatenate([expert.observation, expert.action], axis=1)
  mu, sd = x.mean(0), x.std(0)
  assert sd.min() < 0.2 and sd.max() > 10.0

  def standardized(t):
    return t._replace(observation=(t.observation - mu[:O]) / sd[:O],
                      action=(t.action - mu[O:]) / sd[O:])

  def reward(normalize, e, p, f):
    cfg = TrainConfig(disc=_DISC, reward=RewardConfig(num_atoms=32, standardize=False,
                                                      rule="nearest", relabel=True,
                                                      normalize_features=normalize))
    imit = swil.make_swil(cfg, O, A)
    state = imit.init(jax.random.key(0), e)
    state, _ = imit.update(state, p, e, jax.random.key(4), PolicyContext())
    return state, imit.reward(state, f, PolicyContext())

  state, got = reward(True, expert, policy, fresh)
  np.testing.assert_allclose(state.feature_norm[0], mu, rtol=1e-5)
  np.testing.assert_allclose(state.feature_norm[1], sd, rtol=1e-5)
  plain_state, want = reward(False, standardized(expert), standardized(policy),
                             standardized(fresh))
  assert plain_state.feature_norm is None
  np.testing.assert_allclose(got, want, rtol=1e-4, atol=1e-5)
  np.testing.assert_allclose(state.cache.policy, plain_state.cache.policy, rtol=1e-4, atol=1e-5)
  # and not the plain pipeline on the raw transitions
  _, raw = reward(False, expert, policy, fresh)
  assert not np.allclose(got, raw, rtol=1e-2)


def test_across_env_corr_is_numpy_corrcoef_and_0_for_a_constant_reward():
  from swil_jax.learners import offpolicy
  rng = np.random.default_rng(2)
  a, b = rng.normal(size=16), rng.normal(size=16)
  b = b + 0.5 * a
  np.testing.assert_allclose(offpolicy.across_env_corr(jnp.asarray(a), jnp.asarray(b)),
                             np.corrcoef(a, b)[0, 1], rtol=1e-5)
  np.testing.assert_allclose(offpolicy.across_env_corr(jnp.asarray(a), jnp.asarray(-3 * a + 1)),
                             -1.0, rtol=1e-5)
  assert float(offpolicy.across_env_corr(jnp.zeros(16), jnp.asarray(b))) == 0.0

"""Tests for swil_jax.rewards.sliced_wasserstein: sliced W2 vs POT, the reward vs a brute force."""
import functools
import itertools

import jax
import jax.numpy as jnp
import numpy as np
import ot
import pytest

from swil_jax.rewards import sliced_wasserstein as R

# Jitted once per module, so that loops over cases reuse the compiled code.
REWARD = jax.jit(R.atom_replacement_reward,
                 static_argnames=("normalize", "scale", "method"))
REPLACE = jax.jit(R.replace_atoms, static_argnames=(
    "per_slice", "sequential", "normalize", "scale", "method"))
SLICED = jax.jit(R.sliced_w2)
PROJECTED = jax.jit(R.projected_w2)
MATCH = jax.jit(R.match_expert_atoms, static_argnums=1)


@pytest.fixture(autouse=True)
def _module_x64(x64):
  """float64 for this module only (conftest's x64); the previous setting is restored after."""
  yield


# ----------------------------------------------------------------------------
# NumPy references, written independently of the implementation.
# ----------------------------------------------------------------------------


def np_w2sq(a, b):
  """Exact int_0^1 (F_a^-1 - F_b^-1)^2 du by evaluating at segment midpoints."""
  a, b = np.sort(np.asarray(a, float)), np.sort(np.asarray(b, float))
  n, m = len(a), len(b)
  cuts = np.union1d(np.arange(n + 1) / n, np.arange(m + 1) / m)
  mids = 0.5 * (cuts[:-1] + cuts[1:])
  ia = np.minimum((mids * n).astype(int), n - 1)
  ib = np.minimum((mids * m).astype(int), m - 1)
  return float(np.sum(np.diff(cuts) * (a[ia] - b[ib]) ** 2))


def np_replace_nearest(atoms, x):
  """Replaces the atom nearest to x (ties: the larger value) and re-sorts."""
  atoms = np.array(atoms, float)
  dist = np.abs(atoms - x)
  tied = np.flatnonzero(dist == dist.min())
  j = tied[np.argmax(atoms[tied])]
  out = atoms.copy()
  out[j] = x
  return np.sort(out)


def np_reward(policy, expert, samples, normalize=False):
  """Brute force reward: really replace, re-sort, recompute W2^2 per slice."""
  policy, expert, samples = map(np.asarray, (policy, expert, samples))
  n = policy.shape[1]
  rewards = []
  for x in samples:
    change = [np_w2sq(np_replace_nearest(policy[k], x[k]), expert[k])
              - np_w2sq(policy[k], expert[k]) for k in range(len(x))]
    rewards.append(-np.mean(change) * (1.0 if normalize else n))
  return np.array(rewards)


def np_replace_sequential(policy, expert, samples, per_slice=True):
  """NumPy online replacement loop (brute-force nearest atom, re-sort)."""
  atoms = np.array(policy, float)
  expert = np.asarray(expert)
  n = atoms.shape[1]
  rewards, replaced = [], []
  for x in np.asarray(samples):
    new = np.stack([np_replace_nearest(atoms[k], x[k]) for k in range(len(x))])
    change = np.array([np_w2sq(new[k], expert[k]) - np_w2sq(atoms[k], expert[k])
                       for k in range(len(x))])
    do = change < 0 if per_slice else np.full(len(x), change.mean() < 0)
    atoms = np.where(do[:, None], new, atoms)
    rewards.append(-n * change.mean())
    replaced.append(do)
  return atoms, np.array(rewards), np.array(replaced)


def random_case(rng, num_slices, n, m, batch, kind):
  """Sorted atoms and samples; kind picks continuous, tied or outside data."""
  if kind == "ties":
    # Integer atoms with duplicates; samples on atoms and on midpoints.
    policy = rng.integers(-3, 4, size=(num_slices, n)).astype(float)
    expert = rng.integers(-3, 4, size=(num_slices, m)).astype(float)
    samples = rng.integers(-8, 9, size=(batch, num_slices)) / 2.0
  elif kind == "outside":
    policy = rng.normal(size=(num_slices, n))
    expert = rng.normal(1.0, 2.0, size=(num_slices, m))
    samples = rng.choice([-1.0, 1.0], size=(batch, num_slices)) * rng.uniform(
        3.0, 10.0, size=(batch, num_slices))
  else:
    policy = rng.normal(size=(num_slices, n))
    expert = rng.normal(0.5, 1.5, size=(num_slices, m))
    samples = rng.normal(0.0, 2.0, size=(batch, num_slices))
  return np.sort(policy, axis=1), np.sort(expert, axis=1), samples


# ----------------------------------------------------------------------------
# 1-D and sliced W2.
# ----------------------------------------------------------------------------


def test_w2_hand_computed():
  # sort([3, 1]) = [1, 3], sort([2, 0]) = [0, 2]: mean(1^2, 1^2) = 1.
  np.testing.assert_allclose(R.w2_squared_sorted(jnp.array([3.0, 1.0]),
                                                 jnp.array([2.0, 0.0])), 1.0)
  # a = [0, 1] (mass 1/2 each), b = [0, 1, 2] (mass 1/3 each). Breakpoints
  # 0, 1/3, 1/2, 2/3, 1: (0-0)^2/3 + (0-1)^2/6 + (1-1)^2/6 + (1-2)^2/3 = 1/2.
  np.testing.assert_allclose(R.w2_squared_quantile(jnp.array([1.0, 0.0]),
                                                   jnp.array([2.0, 0.0, 1.0])),
                             0.5, rtol=1e-12)


@pytest.mark.parametrize("n,m", [(7, 5), (1, 4), (6, 4), (10, 10), (3, 12)])
def test_w2_quantile_matches_numpy_and_pot(n, m):
  rng = np.random.default_rng(n * 100 + m)
  a = rng.normal(size=(3, n))
  b = rng.normal(0.3, 2.0, size=(3, m))
  got = np.asarray(R.w2_squared_quantile(a, b))
  want = np.array([np_w2sq(a[i], b[i]) for i in range(3)])
  np.testing.assert_allclose(got, want, rtol=1e-12)
  # POT's wasserstein_1d with p=2 is W2^2 (batched over columns).
  np.testing.assert_allclose(got, ot.wasserstein_1d(a.T, b.T, p=2), rtol=1e-10)


def test_w2_sorted_batched_and_presorted():
  rng = np.random.default_rng(1)
  a, b = rng.normal(size=(2, 3, 8)), rng.normal(size=(3, 8))  # b broadcasts
  got = R.w2_squared_sorted(a, b)
  assert got.shape == (2, 3)
  want = [[np_w2sq(a[i, j], b[j]) for j in range(3)] for i in range(2)]
  np.testing.assert_allclose(got, want, rtol=1e-12)
  np.testing.assert_allclose(
      R.w2_squared_sorted(np.sort(a), np.sort(b), presorted=True), want,
      rtol=1e-12)


@pytest.mark.parametrize("num_x,num_y", [(40, 40), (40, 25)])
def test_sliced_w2_matches_pot(num_x, num_y):
  rng = np.random.default_rng(num_y)
  x = rng.normal(size=(num_x, 5))
  y = rng.normal(0.5, 1.3, size=(num_y, 5))
  proj = rng.normal(size=(5, 7))
  proj /= np.linalg.norm(proj, axis=0, keepdims=True)  # (d, n_proj) as in POT
  got = SLICED(x, y, proj)
  pot = ot.sliced_wasserstein_distance(x, y, projections=proj, p=2)
  np.testing.assert_allclose(got, pot**2, rtol=1e-10)
  got_max = R.max_sliced_w2(x, y, proj)
  pot_max = ot.max_sliced_wasserstein_distance(x, y, projections=proj, p=2)
  np.testing.assert_allclose(got_max, pot_max**2, rtol=1e-10)
  assert got_max > got


def test_generalized_sliced_w2_with_callable():
  rng = np.random.default_rng(2)
  x, y = rng.normal(size=(30, 4)), rng.normal(1.0, 1.0, size=(21, 4))
  w = rng.normal(size=(4, 3))
  g = lambda z: jnp.tanh(z @ w)  # noqa: E731
  per_slice = [np_w2sq(np.tanh(x @ w)[:, k], np.tanh(y @ w)[:, k])
               for k in range(3)]
  np.testing.assert_allclose(jax.jit(lambda x, y: R.generalized_sliced_w2(x, y, g))(x, y),
                             np.mean(per_slice), rtol=1e-12)
  np.testing.assert_allclose(jax.jit(lambda x, y: R.max_sliced_w2(x, y, g))(x, y),
                             np.max(per_slice), rtol=1e-12)
  np.testing.assert_allclose(PROJECTED(g(x), g(y)), per_slice, rtol=1e-12)


def test_sliced_w2_zero_and_permutation_invariant():
  rng = np.random.default_rng(3)
  x, y = rng.normal(size=(20, 3)), rng.normal(size=(13, 3))
  proj = rng.normal(size=(3, 4))
  assert float(SLICED(x, x, proj)) == 0.0
  base = SLICED(x, y, proj)
  assert base > 0.1
  permuted = SLICED(x[rng.permutation(20)], y[rng.permutation(13)], proj)
  np.testing.assert_allclose(permuted, base, rtol=1e-12)


def test_sort_atoms():
  projected = jnp.array([[3.0, -1.0], [1.0, 5.0], [2.0, 0.0]])  # [N=3, K=2]
  np.testing.assert_array_equal(R.sort_atoms(projected),
                                [[1.0, 2.0, 3.0], [-1.0, 0.0, 5.0]])


def test_bad_inputs_raise():
  x = jnp.zeros((5, 3))
  with pytest.raises(ValueError, match="projections must be a \\[d, K\\]"):
    R.sliced_w2(x, x, jnp.zeros((4, 2)))
  with pytest.raises(ValueError, match="same feature size"):
    R.sliced_w2(x, jnp.zeros((5, 2)), jnp.zeros((3, 2)))
  with pytest.raises(ValueError, match="equal sizes"):
    R.w2_squared_sorted(jnp.zeros(3), jnp.zeros(4))
  with pytest.raises(TypeError, match="generalized_sliced_w2"):
    R.sliced_w2(x, x, lambda z: z)
  with pytest.raises(ValueError, match="number of slices K disagrees"):
    R.atom_replacement_reward(jnp.zeros((2, 4)), jnp.zeros((3, 4)),
                              jnp.zeros((5, 2)))
  with pytest.raises(ValueError, match="samples must be \\[B, K\\]"):
    REWARD(jnp.zeros((2, 4)), jnp.zeros((2, 4)),
                              jnp.zeros(2))
  with pytest.raises(ValueError, match="method must be one of"):
    REWARD(jnp.zeros((2, 4)), jnp.zeros((2, 4)),
                              jnp.zeros((1, 2)), method="binary")
  with pytest.raises(ValueError, match="policy_sorted must be"):
    R.push_atoms(R.init_cache(2, 3, 4), jnp.zeros((3, 5)), jnp.zeros((3, 4)))


# ----------------------------------------------------------------------------
# The atom-replacement reward.
# ----------------------------------------------------------------------------


def test_match_expert_atoms_hand_computed():
  # n = 2 policy ranks over m = 3 expert atoms [0, 3, 6]:
  # rank 0 = [0, 1/2): 2 * (0 * 1/3 + 3 * 1/6) = 1;
  # rank 1 = [1/2, 1): 2 * (3 * 1/6 + 6 * 1/3) = 5.
  np.testing.assert_allclose(MATCH(jnp.array([[0.0, 3, 6]]), 2),
                             [[1.0, 5.0]], rtol=1e-12)
  # n = 3 over m = 2 atoms [0, 6]: ranks [0,1/3) -> 0, [1/3,2/3) -> 3, [2/3,1) -> 6.
  np.testing.assert_allclose(MATCH(jnp.array([[0.0, 6]]), 3),
                             [[0.0, 3.0, 6.0]], rtol=1e-12)


def test_reward_hand_computed():
  policy, expert = jnp.array([[0.0, 2.0]]), jnp.array([[1.0, 3.0]])
  # x = 1.5: nearest atom 2 (rank 1, expert 3): (3-1.5)^2 - (3-2)^2 = 1.25.
  # x = 1: equidistant from 0 and 2; the tie goes right (atom 2):
  #   (3-1)^2 - (3-2)^2 = 3. Brute force: {0,1} vs {1,3} has W2^2 = 2.5,
  #   before 1, change 1.5, times n = 2 gives 3.
  # x = -4: below every atom, replaces 0 (rank 0, expert 1): 25 - 1 = 24.
  got = REWARD(policy, expert, jnp.array([[1.5], [1.0],
                                                             [-4.0]]))
  np.testing.assert_allclose(got, [-1.25, -3.0, -24.0], rtol=1e-12)
  np.testing.assert_allclose(
      REWARD(policy, expert, jnp.array([[1.5]]),
                                normalize=True, scale=2.0), [-1.25], rtol=1e-12)
  # n = 1 policy atom 0, expert [1, 3] (e_bar = 2), x = 5: 9 - 4 = 5.
  # Brute force: W2^2 before (1 + 9)/2 = 5, after (16 + 4)/2 = 10.
  np.testing.assert_allclose(
      REWARD(jnp.array([[0.0]]), expert, jnp.array([[5.0]])),
      [-5.0], rtol=1e-12)


SHAPES = [(1, 1), (1, 5), (4, 1), (5, 5), (8, 8), (6, 9), (9, 4), (12, 7)]
KINDS = ["normal", "ties", "outside"]


@pytest.mark.parametrize("n,m", SHAPES)
def test_reward_matches_brute_force(n, m):
  # 8 shapes x 3 kinds x 5 draws = 120 cases of K = 3 slices, B = 4 samples.
  rng = np.random.default_rng(1000 + 10 * n + m)
  reward = REWARD
  reward_norm = functools.partial(REWARD, normalize=True)
  for kind, _ in itertools.product(KINDS, range(5)):
    policy, expert, samples = random_case(rng, 3, n, m, 4, kind)
    want = np_reward(policy, expert, samples)
    scale = 1.0 + np.abs(want).max()
    np.testing.assert_allclose(reward(policy, expert, samples), want,
                               rtol=1e-5, atol=1e-12 * scale,
                               err_msg=f"{kind} n={n} m={m}")
    np.testing.assert_allclose(reward_norm(policy, expert, samples), want / n,
                               rtol=1e-5, atol=1e-12 * scale)


def test_reward_is_exact_sliced_w2_change():
  # normalize=True: reward == SW2^2(before) - SW2^2(after), using sliced_w2 on
  # points whose projections (identity projection) are the atoms.
  rng = np.random.default_rng(4)
  policy, expert, samples = random_case(rng, 3, 10, 7, 6, "normal")
  got = REWARD(policy, expert, samples, normalize=True)
  eye = jnp.eye(3)
  before = SLICED(policy.T, expert.T, eye)
  for b in range(6):
    after_atoms = np.stack([np_replace_nearest(policy[k], samples[b, k])
                            for k in range(3)])
    after = SLICED(after_atoms.T, expert.T, eye)
    np.testing.assert_allclose(got[b], before - after, rtol=1e-9, atol=1e-14)


def test_reward_zero_for_samples_on_atoms_and_identical_sets():
  rng = np.random.default_rng(5)
  policy = np.sort(rng.normal(size=(4, 9)), axis=1)
  expert = np.sort(rng.normal(size=(4, 6)), axis=1)
  on_atoms = policy[:, [0, 4, 8]].T  # each sample replaces an equal atom
  np.testing.assert_array_equal(
      REWARD(policy, expert, on_atoms), np.zeros(3))
  # Policy == expert: every replacement moves away from the expert (reward <= 0).
  off = rng.normal(size=(16, 4))
  assert np.all(np.asarray(REWARD(policy, policy, off)) <= 0)


def test_reward_sample_permutation_jit_vmap():
  rng = np.random.default_rng(6)
  policy, expert, samples = random_case(rng, 5, 32, 20, 16, "normal")
  eager = R.atom_replacement_reward(policy, expert, samples)
  perm = rng.permutation(16)
  np.testing.assert_allclose(
      REWARD(policy, expert, samples[perm]), eager[perm],
      rtol=1e-12)
  np.testing.assert_allclose(
      jax.jit(R.atom_replacement_reward)(policy, expert, samples), eager,
      rtol=1e-12)
  # vmap over a leading axis of 3 atom sets and sample batches (jitted, against the
  # unbatched jitted reward, which equals the eager one above).
  cases = [random_case(rng, 5, 32, 20, 16, "normal") for _ in range(3)]
  stacked = [np.stack(z) for z in zip(*cases)]
  batched = jax.jit(jax.vmap(R.atom_replacement_reward))(*stacked)
  for i, case in enumerate(cases):
    np.testing.assert_allclose(batched[i], REWARD(*case), rtol=1e-12)


@pytest.mark.parametrize("method", ["scan", "scan_unrolled", "sort",
                                    "compare_all"])
def test_reward_search_methods_agree(method):
  rng = np.random.default_rng(7)
  policy, expert, samples = random_case(rng, 3, 11, 11, 9, "ties")
  np.testing.assert_allclose(
      REWARD(policy, expert, samples, method=method),
      np_reward(policy, expert, samples), rtol=1e-9, atol=1e-12)


def test_reward_float32():
  rng = np.random.default_rng(8)
  policy, expert, samples = random_case(rng, 4, 64, 64, 10, "normal")
  jax.config.update("jax_enable_x64", False)  # the fixture restores it
  got = REWARD(policy.astype(np.float32),
                                  expert.astype(np.float32),
                                  samples.astype(np.float32))
  assert got.dtype == jnp.float32
  np.testing.assert_allclose(got, np_reward(policy, expert, samples),
                             rtol=1e-4, atol=1e-4)


# ----------------------------------------------------------------------------
# Replacing atoms.
# ----------------------------------------------------------------------------


@pytest.mark.parametrize("per_slice", [True, False])
@pytest.mark.parametrize("n,m,kind", [(10, 10, "normal"), (7, 12, "ties"),
                                      (1, 3, "normal"), (9, 5, "outside")])
def test_replace_sequential_matches_numpy_loop(per_slice, n, m, kind):
  rng = np.random.default_rng(20 + n + m)
  policy, expert, samples = random_case(rng, 3, n, m, 25, kind)
  atoms, rep = REPLACE(policy, expert, samples, per_slice=per_slice)
  want_atoms, want_reward, want_replaced = np_replace_sequential(
      policy, expert, samples, per_slice=per_slice)
  np.testing.assert_allclose(atoms, want_atoms, rtol=1e-12)
  np.testing.assert_allclose(rep.reward, want_reward, rtol=1e-6,
                             atol=1e-12 * (1 + np.abs(want_reward).max()))
  np.testing.assert_array_equal(rep.replaced, want_replaced)
  if kind != "outside":  # far-out samples never bring the atoms closer
    assert rep.replaced.any() and not rep.replaced.all()
  # Order kept without re-sorting.
  np.testing.assert_array_equal(atoms, np.sort(atoms, axis=1))


def test_replace_lowers_distance_exactly_when_reward_positive():
  rng = np.random.default_rng(9)
  eye = jnp.eye(4)
  seen = set()
  for _ in range(30):
    policy, expert, samples = random_case(rng, 4, 8, 6, 1, "normal")
    before = float(SLICED(policy.T, expert.T, eye))
    reward = float(REWARD(policy, expert, samples)[0])
    atoms, rep = REPLACE(policy, expert, samples, per_slice=False)
    after = float(SLICED(np.asarray(atoms).T, expert.T, eye))
    np.testing.assert_allclose(rep.reward[0], reward, rtol=1e-12)
    if reward > 0:
      assert after < before and rep.replaced.all()
      np.testing.assert_allclose(before - after, reward / 8, rtol=1e-9)
    else:
      assert after == before and not rep.replaced.any()
    seen.add(reward > 0)
    # per_slice: each slice drops where replaced and is unchanged elsewhere.
    atoms, rep = REPLACE(policy, expert, samples)
    w_before = PROJECTED(policy.T, expert.T)
    w_after = PROJECTED(np.asarray(atoms).T, expert.T)
    replaced = np.asarray(rep.replaced[0])
    assert np.all(np.asarray(w_after)[replaced] < np.asarray(w_before)[replaced])
    np.testing.assert_array_equal(np.asarray(w_after)[~replaced],
                                  np.asarray(w_before)[~replaced])
  assert seen == {True, False}


def np_replace_parallel(policy, expert, samples):
  """The documented parallel rule, by loops: best change per (slice, rank)."""
  policy, expert, samples = map(np.asarray, (policy, expert, samples))
  num_slices, n = policy.shape
  atoms = policy.copy()
  wins = np.zeros(samples.shape, bool)
  for k in range(num_slices):
    ebar = np.asarray(MATCH(expert[k], n))
    best = {}
    for b, x in enumerate(samples[:, k]):
      dist = np.abs(policy[k] - x)
      tied = np.flatnonzero(dist == dist.min())
      j = tied[np.argmax(policy[k][tied])]
      if policy[k][j] < x:  # the copy whose rank x takes: the last one < x
        j = np.flatnonzero(policy[k] == policy[k][j])[-1]
      else:  # the first copy >= x
        j = np.flatnonzero(policy[k] == policy[k][j])[0]
      change = (x - ebar[j]) ** 2 - (policy[k][j] - ebar[j]) ** 2
      if change < 0 and (j not in best or change < best[j][0]):
        best[j] = (change, b)
    for j, (_, b) in best.items():
      atoms[k, j] = samples[b, k]
      wins[b, k] = True
  return atoms, wins


def test_replace_parallel_rule():
  rng = np.random.default_rng(10)
  for kind, (n, m) in itertools.product(KINDS, [(6, 6), (5, 9)]):
    policy, expert, samples = random_case(rng, 3, n, m, 40, kind)
    atoms, rep = REPLACE(policy, expert, samples,
                                   sequential=False)
    want_atoms, want_wins = np_replace_parallel(policy, expert, samples)
    np.testing.assert_allclose(atoms, want_atoms, rtol=1e-12)
    np.testing.assert_array_equal(rep.replaced, want_wins)
    np.testing.assert_array_equal(atoms, np.sort(atoms, axis=1))
    np.testing.assert_allclose(
        rep.reward, REWARD(policy, expert, samples),
        rtol=1e-12)
    # Distinct ranks are independent: each slice drops by the winners' changes.
    per_sample_change = np.stack([
        -np.asarray(REWARD(policy[k:k + 1], expert[k:k + 1],
                                              samples[:, k:k + 1]))
        for k in range(3)], axis=1)  # [B, K] n * change
    drop = np.asarray(PROJECTED(policy.T, expert.T)
                      - PROJECTED(np.asarray(atoms).T, expert.T))
    np.testing.assert_allclose(
        drop, -(per_sample_change * want_wins).sum(0) / n, rtol=1e-9,
        atol=1e-13)


# ----------------------------------------------------------------------------
# The snapshot cache.
# ----------------------------------------------------------------------------


def test_cache_ring_and_reward():
  rng = np.random.default_rng(11)
  q, k, n, m, b = 3, 2, 6, 4, 5
  cache = R.init_cache(q, k, n, m, dtype=jnp.float64)
  samples_q = rng.normal(size=(q, b, k))
  cache_reward = jax.jit(R.cache_reward)
  np.testing.assert_array_equal(cache_reward(cache, samples_q), np.zeros(b))
  snaps = [random_case(rng, k, n, m, 1, "normal")[:2] for _ in range(4)]
  push = jax.jit(R.push_atoms)
  for policy, expert in snaps[:2]:
    cache = push(cache, policy, expert)
  np.testing.assert_array_equal(cache.valid, [True, True, False])
  assert int(cache.position) == 2 and int(cache.latest) == 1
  # Mean over the two valid slots only.
  want = np.mean([np_reward(*snaps[i], samples_q[i]) for i in range(2)], axis=0)
  np.testing.assert_allclose(cache_reward(cache, samples_q), want, rtol=1e-9)
  for policy, expert in snaps[2:]:
    cache = push(cache, policy, expert)
  # Wrapped: slot 0 now holds snapshot 3, slots 1, 2 hold snapshots 1, 2.
  assert int(cache.position) == 1 and bool(cache.valid.all())
  np.testing.assert_array_equal(cache.policy[0], snaps[3][0])
  np.testing.assert_array_equal(cache.expert[2], snaps[2][1])
  order = [3, 1, 2]
  want = np.mean([np_reward(*snaps[order[i]], samples_q[i]) for i in range(q)],
                 axis=0)
  np.testing.assert_allclose(
      jax.jit(R.cached_reward)(cache.policy, cache.expert, samples_q), want,
      rtol=1e-9)
  scaled = jax.jit(functools.partial(R.cached_reward, scale=0.5,
                                     normalize=True))
  np.testing.assert_allclose(scaled(cache.policy, cache.expert, samples_q),
                             0.5 * want / n, rtol=1e-9)


def test_cache_replace_atoms_skips_invalid_slots():
  rng = np.random.default_rng(12)
  cache = R.init_cache(2, 3, 8, dtype=jnp.float64)
  policy, expert, _ = random_case(rng, 3, 8, 8, 1, "normal")
  cache = R.push_atoms(cache, policy, expert)
  samples_q = rng.normal(size=(2, 12, 3))
  new_cache, rep = jax.jit(R.cache_replace_atoms)(cache, samples_q)
  want_atoms, want_reward, want_replaced = np_replace_sequential(
      policy, expert, samples_q[0])
  np.testing.assert_allclose(new_cache.policy[0], want_atoms, rtol=1e-12)
  np.testing.assert_array_equal(new_cache.policy[1], np.zeros((3, 8)))
  np.testing.assert_allclose(rep.reward, want_reward, rtol=1e-6, atol=1e-12)
  np.testing.assert_array_equal(rep.replaced[0], want_replaced)
  assert not rep.replaced[1].any()

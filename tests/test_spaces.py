"""Tests for swil_jax.rewards.spaces: hand-built concatenations for every space."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from swil_jax import config
from swil_jax.rewards import spaces
from swil_jax import types

# Two transitions, O = 2, A = 1.
OBS = np.array([[1., 2.], [3., 4.]], np.float32)
ACT = np.array([[5.], [6.]], np.float32)
NEXT = np.array([[7., 8.], [9., 10.]], np.float32)
TERM = np.array([0., 1.], np.float32)

EXPECTED = {
    "s": [[1, 2], [3, 4]],
    "sa": [[1, 2, 5], [3, 4, 6]],
    "ss": [[1, 2, 7, 8], [3, 4, 9, 10]],
    "sas": [[1, 2, 5, 7, 8], [3, 4, 6, 9, 10]],
    "sas_absorbing": [[1, 2, 5, 7, 8, 0], [3, 4, 6, 9, 10, 1]],
}


@pytest.mark.parametrize("space", config.SPACES)
def test_features_hand_computed(space):
  got = spaces.features(OBS, ACT, NEXT, TERM, space)
  np.testing.assert_array_equal(np.asarray(got), np.array(EXPECTED[space]))
  assert got.dtype == jnp.float32


@pytest.mark.parametrize("space,size", [
    ("s", 11), ("sa", 14), ("ss", 22), ("sas", 25), ("sas_absorbing", 26)])
def test_feature_size_hopper(space, size):
  # Hopper: O = 11, A = 3. sas = 11 + 3 + 11 = 25, + 1 flag = 26.
  assert spaces.feature_size(11, 3, space) == size


@pytest.mark.parametrize("space", config.SPACES)
def test_feature_size_matches_features(space):
  got = spaces.features(OBS, ACT, NEXT, TERM, space)
  assert got.shape == (2, spaces.feature_size(2, 1, space))


def test_bool_termination_becomes_float_flag():
  got = spaces.features(OBS, ACT, NEXT, np.array([True, False]), "sas_absorbing")
  np.testing.assert_array_equal(np.asarray(got[:, -1]), [1., 0.])


def test_transition_features_and_leading_dims():
  # [T=3, E=2, ...] stacks, as a scan over parallel envs produces.
  key = jax.random.key(0)
  k1, k2, k3 = jax.random.split(key, 3)
  t = types.Transition(
      observation=jax.random.normal(k1, (3, 2, 4)),
      action=jax.random.normal(k2, (3, 2, 2)),
      reward=jnp.zeros((3, 2)),
      next_observation=jax.random.normal(k3, (3, 2, 4)),
      termination=jnp.ones((3, 2)),
      truncation=jnp.zeros((3, 2)))
  got = spaces.transition_features(t, "sas_absorbing")
  assert got.shape == (3, 2, 4 + 2 + 4 + 1)
  np.testing.assert_array_equal(got[..., :4], t.observation)
  np.testing.assert_array_equal(got[..., 4:6], t.action)
  np.testing.assert_array_equal(got[..., 6:10], t.next_observation)
  np.testing.assert_array_equal(got[..., 10], 1.0)


@pytest.mark.parametrize("space", config.SPACES)
def test_jit_and_vmap_agree(space):
  fn = lambda o, a, n, d: spaces.features(o, a, n, d, space)
  eager = fn(OBS, ACT, NEXT, TERM)
  np.testing.assert_array_equal(jax.jit(fn)(OBS, ACT, NEXT, TERM), eager)
  np.testing.assert_array_equal(jax.vmap(fn)(OBS, ACT, NEXT, TERM), eager)


def test_unknown_space_names_valid_ones():
  with pytest.raises(ValueError, match="'sasa'.*s, sa, ss, sas, sas_absorbing"):
    spaces.features(OBS, ACT, NEXT, TERM, "sasa")
  with pytest.raises(ValueError, match="valid spaces"):
    spaces.feature_size(2, 1, "SA")


def test_shape_mismatches_raise():
  with pytest.raises(ValueError, match="action"):
    spaces.features(OBS, ACT[:1], NEXT, TERM, "sa")
  with pytest.raises(ValueError, match="next_obs"):
    spaces.features(OBS, ACT, NEXT[:, :1], TERM, "ss")
  with pytest.raises(ValueError, match="termination"):
    spaces.features(OBS, ACT, NEXT, TERM[:, None], "sas_absorbing")

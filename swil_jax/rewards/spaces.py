"""The measurable space X that demonstrations and policy samples live in.

SWIL compares the policy's and the expert's occupancy measures on one of the
spaces of the paper's ablation (Section 3.4 and the space list of Section 3):
S, S x A, S x S, S x A x S, and S x A x S x {0, 1} with an absorbing flag.
Demos and replay samples both go through `features`, so the two sets of atoms
are always built the same way.

Shapes: O observation size, A action size, F feature size, `...` any batch dims.
"""
import jax
import jax.numpy as jnp

from swil_jax import config
from swil_jax import types

# Blocks concatenated, in order, for each space.
_LAYOUT = {
    "s": ("obs",),
    "sa": ("obs", "action"),
    "ss": ("obs", "next_obs"),
    "sas": ("obs", "action", "next_obs"),
    "sas_absorbing": ("obs", "action", "next_obs", "flag"),
}
assert tuple(_LAYOUT) == config.SPACES


def _check_space(space: str) -> tuple[str, ...]:
  try:
    return _LAYOUT[space]
  except (KeyError, TypeError):
    raise ValueError(
        f"unknown measurable space {space!r}; valid spaces are "
        f"{', '.join(config.SPACES)}") from None


def feature_size(obs_size: int, action_size: int, space: str) -> int:
  """Length F of the feature vector of one transition in `space`.

  Args:
    obs_size: O.
    action_size: A.
    space: one of `config.SPACES`.

  Returns:
    O for "s", O + A for "sa", 2 O for "ss", 2 O + A for "sas" and
    2 O + A + 1 for "sas_absorbing".

  Raises:
    ValueError: unknown space, or a negative size.
  """
  layout = _check_space(space)
  if obs_size < 1 or action_size < 0:
    raise ValueError(
        f"obs_size must be >= 1 and action_size >= 0, got {obs_size}, {action_size}")
  sizes = {"obs": obs_size, "action": action_size, "next_obs": obs_size, "flag": 1}
  return sum(sizes[block] for block in layout)


def features(obs: jax.Array, action: jax.Array, next_obs: jax.Array,
             termination: jax.Array, space: str) -> jax.Array:
  """Maps a batch of transitions to points of the measurable space.

  Args:
    obs: [..., O] states s_t.
    action: [..., A] actions a_t.
    next_obs: [..., O] states s_{t+1}.
    termination: [...] 1.0 where s_{t+1} is terminal (absorbing), else 0.0.
    space: one of `config.SPACES`:
      "s" -> s_t; "sa" -> [s_t, a_t]; "ss" -> [s_t, s_{t+1}];
      "sas" -> [s_t, a_t, s_{t+1}];
      "sas_absorbing" -> [s_t, a_t, s_{t+1}, termination].

  Returns:
    [..., F] features, F = `feature_size(O, A, space)`, in the dtype of `obs`.
    Inputs the space does not use are not read (they may be any shape).

  Raises:
    ValueError: unknown space, or batch/feature shapes that do not agree.
  """
  layout = _check_space(space)
  obs = jnp.asarray(obs)
  if obs.ndim < 1:
    raise ValueError(f"obs must be [..., O], got shape {obs.shape}")
  batch = obs.shape[:-1]
  blocks = []
  for block in layout:
    if block == "obs":
      value = obs
    elif block == "action":
      value = jnp.asarray(action)
      if value.ndim < 1 or value.shape[:-1] != batch:
        raise ValueError(
            f"action must be [..., A] with batch dims {batch} like obs, "
            f"got shape {value.shape}")
    elif block == "next_obs":
      value = jnp.asarray(next_obs)
      if value.shape != obs.shape:
        raise ValueError(
            f"next_obs must have the shape of obs {obs.shape}, got {value.shape}")
    else:
      value = jnp.asarray(termination)
      if value.shape != batch:
        raise ValueError(
            f"termination must be [...] with batch dims {batch}, got shape "
            f"{value.shape}")
      value = value[..., None]
    blocks.append(value.astype(obs.dtype))
  if len(blocks) == 1:
    return blocks[0]
  return jnp.concatenate(blocks, axis=-1)


def transition_features(t: types.Transition, space: str) -> jax.Array:
  """`features` of a `Transition` (or a batch/stack of them).

  Args:
    t: transitions with observation [..., O], action [..., A],
      next_observation [..., O] and termination [...].
    space: one of `config.SPACES`.

  Returns:
    [..., F] features.
  """
  return features(t.observation, t.action, t.next_observation, t.termination,
                  space)


# ----------------------------------------------------------------------------- absorbing states
# DAC's treatment of terminations (Kostrikov et al. 2018), shared by the DAC baseline and
# SWIL (`RewardConfig.absorbing`). A terminal transition (s, a, s_T) leads to the
# absorbing state s_abs, which loops on itself forever with action 0. Every feature
# vector gets one extra indicator coordinate: 0 for real transitions, 1 for the
# absorbing self-loop (whose other coordinates are those of (0, 0, 0, term=1)). The
# measures compared hold one absorbing self-loop per termination, and the critic, which
# stops bootstrapping at termination, gets the absorbing tail folded into the terminal
# step's reward (`absorbing_tail`). This is unlike space "sas_absorbing", which only
# appends the termination flag as a feature: there the TD target still cuts at 0.


def with_absorbing_indicator(x: jax.Array) -> jax.Array:
  """[..., F] features of real transitions -> [..., F + 1] with indicator 0."""
  return jnp.concatenate([x, jnp.zeros(x.shape[:-1] + (1,), x.dtype)], axis=-1)


def absorbing_features(obs_size: int, action_size: int, space: str) -> jax.Array:
  """The absorbing self-loop (s_abs, 0, s_abs): [features(0, 0, 0, term=1), 1]. -> [F + 1]."""
  zero_obs, zero_act = jnp.zeros((obs_size,)), jnp.zeros((action_size,))
  x = features(zero_obs, zero_act, zero_obs, jnp.ones(()), space)
  return jnp.concatenate([x, jnp.ones((1,))])


def absorbing_tail(r: jax.Array, r_absorbing: jax.Array, termination: jax.Array,
                   discount: float) -> jax.Array:
  """r + term * gamma / (1 - gamma) * r_abs: the absorbing tail folded into the reward.

  The absorbing state's value is sum_k gamma^k r_abs = r_abs / (1 - gamma) (its action
  is fixed, so no entropy term), reached one step after the terminal transition.

  Args:
    r: [B] reward of the transitions themselves.
    r_absorbing: scalar (or [B]) reward of the absorbing self-loop.
    termination: [B] 1.0 where s' is terminal (absorbing).
    discount: gamma < 1.

  Returns:
    [B] rewards for a critic that stops bootstrapping at termination.
  """
  return r + termination * (discount / (1.0 - discount)) * r_absorbing


def mix_absorbing(x: jax.Array, termination: jax.Array, x_abs: jax.Array,
                  key: jax.Array) -> jax.Array:
  """N draws without replacement from the N rows plus one absorbing row per termination.

  The empirical measure of a batch with absorbing states holds its N real samples
  (indicator 0) and sum(termination) copies of the absorbing self-loop. To keep N
  points (a fixed atom count), N of those N + T points are drawn uniformly without
  replacement: random priorities, invalid slots last, top N.

  Args:
    x: [N, F + 1] real features (with indicator, `with_absorbing_indicator`).
    termination: [N] 1.0 where the transition ended in a terminal state.
    x_abs: [F + 1] the absorbing self-loop (`absorbing_features`).
    key: PRNG key.

  Returns:
    [N, F + 1]: a uniform subsample of size N of the augmented multiset; equal to a
    permutation of x when there is no termination.
  """
  n = x.shape[0]
  pool = jnp.concatenate([x, jnp.broadcast_to(x_abs, x.shape)], axis=0)     # [2N, F+1]
  valid = jnp.concatenate([jnp.ones((n,), bool), termination > 0])
  priority = jnp.where(valid, jax.random.uniform(key, (2 * n,)), -1.0)
  _, idx = jax.lax.top_k(priority, n)
  return pool[idx]

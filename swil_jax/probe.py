"""A probe env where imitation is the only way to score: "point_goal".

A point on a rail, x in [-1, 1], moves by x' = clip(x + STEP * a, -1, 1) for an action
a in [-1, 1]; episodes start at x ~ U(-1, 1) and never terminate (the wrapper's time
limit ends them). The env reward exp(-((x' - TARGET) / WIDTH)^2) scores how close the
point stays to TARGET, which only the demonstrations show: the scripted expert
(`goal_controller`) drives there and holds. SAC's entropy bonus alone gives a random
walk, a constant action parks the point at a rail end (reward ~0 there), a
sign-flipped imitation reward drives away from the demos, so a learning check on this
env fails under both controls, unlike inverted_pendulum, which the entropy bonus alone
balances (issue 13).

Observation [x] (O = 1), action [a] (A = 1). Pure jax.numpy: ~10^6 steps/s on a CPU.
"""
import jax
import jax.numpy as jnp
from brax import envs as brax_envs
from brax.envs.base import Env, State

from swil_jax.types import Transition

NAME = "point_goal"
TARGET = 0.5
STEP = 0.1
WIDTH = 0.15


class PointGoal(Env):
  """See the module docstring. `backend` is accepted and ignored (no physics)."""

  def __init__(self, backend: str = "none", **kwargs):
    del kwargs
    self._backend = backend

  def reset(self, rng: jax.Array) -> State:
    x = jax.random.uniform(rng, (1,), minval=-1.0, maxval=1.0)
    zero = jnp.zeros(())
    return State(pipeline_state=None, obs=x, reward=zero, done=zero, metrics={}, info={})

  def step(self, state: State, action: jax.Array) -> State:
    x = jnp.clip(state.obs + STEP * jnp.clip(action, -1.0, 1.0), -1.0, 1.0)
    reward = jnp.exp(-jnp.square((x[0] - TARGET) / WIDTH))
    return state.replace(obs=x, reward=reward, done=jnp.zeros(()))

  @property
  def observation_size(self) -> int:
    return 1

  @property
  def action_size(self) -> int:
    return 1

  @property
  def backend(self) -> str:
    return self._backend


brax_envs.register_environment(NAME, PointGoal)


def goal_controller(obs: jax.Array) -> jax.Array:
  """The scripted expert: obs [..., 1] -> action [..., 1] driving x to TARGET."""
  return jnp.clip((TARGET - obs) / STEP, -1.0, 1.0)


def goal_rollout(episodes: int, length: int, *, seed: int = 0) -> Transition:
  """Full episodes of `goal_controller` (see `scripted.controller_rollout`)."""
  from swil_jax.scripted import controller_rollout
  return controller_rollout(PointGoal(), goal_controller, episodes, length, seed=seed)

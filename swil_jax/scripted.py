"""A scripted expert for Brax's inverted_pendulum (demos for the CPU main job and tests).

A PD law on the pole angle, angular velocity, cart position and velocity,
a = clip(10 theta + 2 theta' + 0.5 x + 0.5 x', -1, 1), balances the pole for full
1000-step episodes on the positional backend, while a random policy falls within
~20 steps.
"""
import jax
import jax.numpy as jnp
import numpy as np

from swil_jax.types import Transition

GAINS = (10.0, 2.0, 0.5, 0.5)  # angle, angular velocity, cart position, cart velocity


def pendulum_controller(obs: jax.Array, target_x: float = 0.0) -> jax.Array:
  """obs [..., 4] = (cart x, pole angle, cart v, pole angular v) -> action [..., 1].

  target_x: the cart position the controller holds (0: the rail's centre). The env's
  reward (1 per step upright) does not depend on it, so a policy that holds the cart at
  target_x has imitated the demonstration, not just balanced the pole.
  """
  kp, kd, kx, kv = GAINS
  u = (kp * obs[..., 1:2] + kd * obs[..., 3:4] + kx * (obs[..., 0:1] - target_x)
       + kv * obs[..., 2:3])
  return jnp.clip(u, -1.0, 1.0)


def controller_rollout(env, controller, episodes: int, length: int, *,
                       seed: int = 0) -> Transition:
  """Full episodes of `controller` (obs [E, O] -> action [E, A]) in a Brax `env`:
  Transition of [E, T, ...] float32 numpy arrays, truncation 1 at each episode's last
  step. Raises RuntimeError if an episode terminates (not a demonstration)."""
  state = jax.vmap(env.reset)(jax.random.split(jax.random.PRNGKey(seed), episodes))

  def body(s, _):
    a = controller(s.obs)
    ns = jax.vmap(env.step)(s, a)
    return ns, Transition(observation=s.obs, action=a, reward=ns.reward,
                          next_observation=ns.obs, termination=ns.done,
                          truncation=jnp.zeros_like(ns.done))

  _, t = jax.jit(lambda s: jax.lax.scan(body, s, None, length=length))(state)
  t = jax.tree.map(lambda x: np.array(jnp.swapaxes(x, 0, 1), np.float32), t)
  if np.any(t.termination):
    raise RuntimeError("the scripted controller fell: not a demonstration")
  t.truncation[:, -1] = 1.0
  return t


def pendulum_rollout(episodes: int, length: int, *, backend: str = "positional",
                     seed: int = 0, target_x: float = 0.0) -> Transition:
  """Full episodes of `pendulum_controller` (see `controller_rollout`)."""
  from brax import envs
  env = envs.get_environment("inverted_pendulum", backend=backend)
  return controller_rollout(env, lambda obs: pendulum_controller(obs, target_x), episodes,
                            length, seed=seed)

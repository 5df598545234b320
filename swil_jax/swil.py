"""SWIL as an `ImitationReward`: projection net + cached sorted atoms + eq. (5) reward.

State flow (Q = RewardConfig.num_cached snapshots, K slices, n atoms):
  update: one gradient step of g on replay vs expert features, then the updated g
      projects n replay and n expert samples; their per-slice sorted values become
      the newest snapshot (g's variables, policy atoms [K, n], expert atoms [K, n])
      in a ring of Q snapshots.
  reward: each valid snapshot projects the batch with its own g and scores it
      against its own atoms (so atoms and reward-time projections always come
      from the same net: the authors' code had them disagree, REFERENCES.md);
      the reward is the mean over valid snapshots.
  observe: with `replace_atoms`, freshly collected samples replace their nearest
      policy atom (in every cached snapshot, each with its own net) where that
      lowers the distance (paper 3.4), sequentially in env order.
"""
from typing import Any

import flax
import jax
import jax.numpy as jnp

from swil_jax import discriminator, imitation, reward as sw, spaces
from swil_jax.imitation import PolicyContext
from swil_jax.types import Transition


@flax.struct.dataclass
class SWILState:
  disc: discriminator.DiscState
  snapshots: Any              # g's variables stacked on a leading axis Q, slot = cache slot
  cache: sw.AtomCache         # sorted atoms [Q, K, n] of each snapshot, valid mask, position
  loc: jax.Array              # [Q, K] per-slice shift of each snapshot (0 if not standardized)
  scale: jax.Array            # [Q, K] per-slice unit of each snapshot (1 if not standardized)


def features(t: Transition, space: str) -> jax.Array:
  return spaces.features(t.observation, t.action, t.next_observation, t.termination, space)


def make_swil(cfg: Any, obs_size: int, action_size: int) -> imitation.ImitationReward:
  """SWIL reward for a TrainConfig (uses cfg.disc and cfg.reward)."""
  dcfg, rcfg = cfg.disc, cfg.reward
  nets = discriminator.make_nets(dcfg)
  fsize = spaces.feature_size(obs_size, action_size, rcfg.space)
  q, n = rcfg.num_cached, rcfg.num_atoms
  batch = max(dcfg.batch_size, n)

  def init(key: jax.Array, expert: Transition) -> SWILState:
    del expert
    disc = discriminator.init(nets, key, fsize)
    return SWILState(
        disc=disc,
        snapshots=jax.tree.map(lambda v: jnp.zeros((q,) + v.shape, v.dtype), disc.variables),
        cache=sw.init_cache(q, nets.module.num_outputs, n),
        loc=jnp.zeros((q, nets.module.num_outputs)), scale=jnp.ones((q, nets.module.num_outputs)))

  def update(state: SWILState, policy: Transition, expert: Transition, key: jax.Array,
             ctx: PolicyContext) -> tuple[SWILState, dict]:
    del ctx
    xp, xe = features(policy, rcfg.space), features(expert, rcfg.space)
    disc, metrics = discriminator.update(nets, state.disc, xp[: dcfg.batch_size],
                                         xe[: dcfg.batch_size], key, dcfg)
    v = disc.variables
    pp, pe = discriminator.apply(nets, v, xp[:n]), discriminator.apply(nets, v, xe[:n])
    if rcfg.standardize:
      both = jnp.concatenate([pp, pe], axis=0)
      loc, unit = jnp.mean(both, axis=0), jnp.std(both, axis=0) + 1e-6
    else:
      loc, unit = jnp.zeros(pp.shape[1]), jnp.ones(pp.shape[1])
    pa, ea = sw.sort_atoms((pp - loc) / unit), sw.sort_atoms((pe - loc) / unit)
    slot = state.cache.position
    snapshots = jax.tree.map(lambda stack, x: stack.at[slot].set(x), state.snapshots, v)
    metrics = dict(metrics, sw2_atoms=jnp.mean(sw.projected_w2(pa.T, ea.T)),
                   projection_scale=jnp.mean(unit))
    return SWILState(disc=disc, snapshots=snapshots, cache=sw.push_atoms(state.cache, pa, ea),
                     loc=state.loc.at[slot].set(loc), scale=state.scale.at[slot].set(unit)
                     ), metrics

  def project_q(state: SWILState, t: Transition) -> jax.Array:
    """[Q, B, K]: the batch projected by every cached snapshot's net."""
    x = features(t, rcfg.space)
    proj = jax.vmap(lambda v: discriminator.apply(nets, v, x))(state.snapshots)
    return (proj - state.loc[:, None, :]) / state.scale[:, None, :]

  def reward(state: SWILState, batch_t: Transition, ctx: PolicyContext) -> jax.Array:
    del ctx
    return (sw.cache_reward(state.cache, project_q(state, batch_t), scale=rcfg.scale)
            + rcfg.offset)

  def observe(state: SWILState, fresh: Transition, ctx: PolicyContext):
    if not rcfg.replace_atoms:
      return imitation.no_observe(state, fresh, ctx)
    cache, _ = sw.cache_replace_atoms(state.cache, project_q(state, fresh))
    return state.replace(cache=cache), fresh.reward

  return imitation.ImitationReward(name="swil", init=init, update=update, observe=observe,
                                   reward=reward, relabel=True, update_batch_size=batch)


imitation.register("swil", make_swil)

"""The off-policy learner: SAC with an imitation reward, wired into scan-compiled steps.

Data flow of one *iteration* (all E envs step once):
  policy acts -> envs step -> imitation.observe (per-env online reward state) ->
  replay insert -> G = round(E * utd_ratio) SAC updates, each on a replay batch
  relabelled by the imitation reward.
A *period* is P iterations followed by D projection-net/discriminator updates, with
P * E / D ~= DiscConfig.update_every env steps. A *chunk* is a `lax.scan` over
periods covering `log_every` env steps; it is the one jitted (and seed-vmapped)
training function. The host loop (swil_jax/train.py) only logs, evaluates and
checkpoints between chunks. Before the first chunk, a prefill scan fills the buffer
with `learning_starts` env steps of uniformly random actions (or, with prefill_actions
"policy", the initial policy's samples), then runs one period's discriminator
updates so that the reward has atoms. `OffPolicySizes` holds these loop sizes
(`make_sizes`); the host loop sees only the `pipeline.Schedule` made from them
(`make_schedule`).
"""
import dataclasses
import functools
import math
from typing import Any, Callable, NamedTuple, Optional

import jax
import jax.numpy as jnp

from swil_jax import demos as demos_lib
from swil_jax import replay as replay_lib
from swil_jax import rollout
from swil_jax import sac as sac_lib
from swil_jax.config import TrainConfig
from swil_jax.rewards.interface import ImitationReward, PolicyContext
from swil_jax.pipeline import (Learner, Pipeline, RunInit, Schedule, ShardAxis, TrainState,
                               checkpoint_chunks, count_nonfinite, eval_chunks)
from swil_jax.types import Transition


@dataclasses.dataclass(frozen=True)
class OffPolicySizes:
  """The off-policy learner's static loop sizes (module docstring), from `make_sizes`.

  Attributes:
    num_envs: E, envs stepped together; one iteration takes E env steps.
    sac_updates_per_iter: G = round(E * utd_ratio), SAC updates after each iteration.
    iters_per_period: P, iterations of one period.
    disc_updates_per_period: D, imitation (projection-net/discriminator) updates at the
      end of each period (and once after the prefill); 0 for a reward that makes none.
    prefill_iters: prefill iterations of `init` (learning_starts / E, rounded up).
    periods_per_chunk: periods of one chunk (log_every / (P E), rounded).
  """
  num_envs: int
  sac_updates_per_iter: int
  iters_per_period: int
  disc_updates_per_period: int
  prefill_iters: int
  periods_per_chunk: int

  @property
  def chunk_env_steps(self) -> int:
    """Env steps of one chunk (all envs of one seed)."""
    return self.periods_per_chunk * self.iters_per_period * self.num_envs

  @property
  def prefill_env_steps(self) -> int:
    """Env steps of the prefill."""
    return self.prefill_iters * self.num_envs


def make_sizes(cfg: TrainConfig, uses_updates: bool = True) -> OffPolicySizes:
  """The loop sizes of `cfg` (uses_updates: the reward's, see rewards.interface)."""
  e = cfg.num_envs
  g = max(1, round(e * cfg.utd_ratio))
  if uses_updates:
    p = max(1, round(cfg.disc.update_every / e))
    d = max(1, round(p * e / cfg.disc.update_every))
  else:
    p, d = 1, 0
  per_chunk = max(1, round(cfg.log_every / (p * e)))
  return OffPolicySizes(num_envs=e, sac_updates_per_iter=g, iters_per_period=p,
                        disc_updates_per_period=d,
                        prefill_iters=math.ceil(cfg.learning_starts / e),
                        periods_per_chunk=per_chunk)


def make_schedule(cfg: TrainConfig, uses_updates: bool = True) -> Schedule:
  """The host loop's Schedule of `make_train(cfg, ...)`: chunks up to cfg.total_steps
  (prefill included), eval_every and checkpoint_every in chunks."""
  sizes = make_sizes(cfg, uses_updates)
  chunk_steps = sizes.chunk_env_steps
  return Schedule(
      num_chunks=max(1, math.ceil((cfg.total_steps - sizes.prefill_env_steps) / chunk_steps)),
      chunk_env_steps=chunk_steps, prefill_env_steps=sizes.prefill_env_steps,
      eval_every_chunks=eval_chunks(cfg.eval_every, chunk_steps),
      checkpoint_every_chunks=checkpoint_chunks(cfg.checkpoint_every, chunk_steps))


class Stages(NamedTuple):
  """One seed's stage functions of `make_train` (un-jitted; callers vmap and jit), the
  pieces a chunk is made of, exposed so that each can be timed on its own.

  collect(state, key, random_actions) -> (state, fresh Transition [E], stored reward [E]);
  sac_updates(state, key) -> (state, metrics): the G SAC updates of one iteration;
  disc_updates(state, expert, key) -> (state, metrics): the D updates of one period;
  iteration(state, None) -> (state, metrics): collect + sac_updates;
  period(state, expert) -> (state, metrics): P iterations + disc_updates.
  """
  collect: Callable
  sac_updates: Callable
  disc_updates: Callable
  iteration: Callable
  period: Callable


def _mean_metrics(m: dict) -> dict:
  return {k: jnp.mean(v) for k, v in m.items()}


def across_env_corr(a: jax.Array, b: jax.Array) -> jax.Array:
  """Pearson correlation of a [E] and b [E] across the envs of one step; 0 where either
  is constant (a zeroed reward, one env)."""
  da, db = a - jnp.mean(a), b - jnp.mean(b)
  sa, sb = jnp.sqrt(jnp.mean(da ** 2)), jnp.sqrt(jnp.mean(db ** 2))
  ok = (sa > 1e-8) & (sb > 1e-8)
  return jnp.where(ok, jnp.mean(da * db) / jnp.where(ok, sa * sb, 1.0), 0.0)


def make_train(cfg: TrainConfig, env: Any, eval_env: Any, imit: ImitationReward,
               *, axis_name: Optional[str] = None, axis_size: int = 1) -> Pipeline:
  """Wires the stages into (init, chunk, evaluate) for ONE seed; callers vmap.

  axis_name, axis_size: env sharding (swil_jax/sharding.py, under shard_map over
  `axis_size` devices): this instance then steps num_envs / axis_size envs into its
  own buffer_size / axis_size replay shard and samples sac.batch_size / axis_size per
  SAC step (gradients pmean'd); fresh transitions and imitation-update samples are
  all-gathered so the normalizer and the imitation state see all of them. None: the
  plain one-device program.
  """
  obs_size, action_size = rollout.obs_size(env), rollout.action_size(env)
  nets = sac_lib.make_networks(obs_size, action_size, cfg.sac)
  sizes = make_sizes(cfg, imit.uses_updates)
  e = sizes.num_envs
  # --- env-sharding hook (swil_jax/sharding.py); identities when axis_name is None.
  shard = ShardAxis(axis_name, axis_size)
  e_local = shard.local(e, "num_envs")
  batch_local = shard.local(cfg.sac.batch_size, "sac.batch_size")
  capacity = shard.local(cfg.buffer_size, "buffer_size")
  update_local = (shard.local(imit.update_batch_size, "the imitation update batch")
                  if sizes.disc_updates_per_period else 0)
  # ---

  # The env step as one jitted function of (state, action): traced once for every call
  # with the same shapes (init's example transition, the prefill, each chunk's collect),
  # where tracing it inline repeats the env's whole step each time (seconds per trace for
  # Brax's positional and MJX pipelines). Nested in the caller's program, it runs the same.
  step_env = jax.jit(functools.partial(rollout.step, env))

  def ctx_for(sac_state) -> PolicyContext:
    return PolicyContext(
        log_prob=lambda o, a: sac_lib.policy_log_prob(nets, sac_state, o, a))

  def collect(state: TrainState, key: jax.Array, random_actions: bool
              ) -> tuple[TrainState, Transition, jax.Array]:
    obs = state.env_state.obs
    if random_actions:
      action = jax.random.uniform(shard.key(key), (e_local, action_size), minval=-1.0, maxval=1.0)
    else:
      action = sac_lib.act(nets, state.sac, obs, shard.key(key), deterministic=False)
    env_state, fresh = step_env(state.env_state, action)
    everyone = shard.gather(fresh)   # all envs' transitions (== fresh when unsharded)
    imit_state, stored = imit.observe(state.imitation, everyone, ctx_for(state.sac))
    sac_state = sac_lib.update_normalizer(state.sac, everyone.observation)
    buffer = replay_lib.insert(state.replay, fresh._replace(reward=shard.own(stored)))
    return state.replace(env_state=env_state, replay=buffer, sac=sac_state, imitation=imit_state,
                         env_steps=state.env_steps + e), everyone, stored

  g, delay = sizes.sac_updates_per_iter, cfg.sac.policy_delay
  # The actor steps on every delay-th SAC update. When G is a multiple of delay, each
  # iteration's updates start on an actor step (sac.steps advances by G), so the
  # schedule is static: groups of [actor + critic update, delay - 1 critic-only updates],
  # and the actor's passes are not computed on the updates that would discard them.
  static_delay = delay > 1 and g % delay == 0

  def sac_updates(state: TrainState, key: jax.Array) -> tuple[TrainState, dict]:
    def sac_step(sac_state, k, actor_step=None):
      k_batch, k_update = jax.random.split(k)
      batch = replay_lib.sample(state.replay, shard.key(k_batch), batch_local)
      if imit.relabel:
        batch = batch._replace(reward=imit.reward(state.imitation, batch, ctx_for(sac_state)))
      sac_state, m = sac_lib.update(nets, sac_state, batch, shard.key(k_update), cfg.sac,
                                    axis_name=shard.reduce_axis, actor_step=actor_step)
      r = shard.gather(batch.reward)
      m = dict(m, reward_mean=jnp.mean(r), reward_std=jnp.std(r),
               reward_min=jnp.min(r), reward_max=jnp.max(r),
               reward_pos_frac=jnp.mean((r > 0).astype(jnp.float32)))
      return sac_state, m

    def group(sac_state, ks):   # ks [delay]: one actor update, then critic-only ones
      ms = []
      for i in range(delay):
        sac_state, m = sac_step(sac_state, ks[i], actor_step=i == 0)
        ms.append(m)
      # the mean over the group's updates of each metric they report (the actor's: one)
      return sac_state, {k: jnp.mean(jnp.stack([m[k] for m in ms if k in m])) for k in ms[0]}

    keys = jax.random.split(key, g)
    if static_delay:
      sac_state, ms = jax.lax.scan(group, state.sac, keys.reshape((g // delay, delay)))
    else:
      sac_state, ms = jax.lax.scan(sac_step, state.sac, keys)
    return state.replace(sac=sac_state), _mean_metrics(ms)

  def disc_updates(state: TrainState, expert: Transition, key: jax.Array) -> tuple[TrainState, dict]:
    ctx = ctx_for(state.sac)

    def imitation_step(imit_state, k):
      k_p, k_e, k_u = jax.random.split(k, 3)
      policy = shard.gather(replay_lib.sample(state.replay, shard.key(k_p), update_local))
      demo = demos_lib.sample_expert(expert, k_e, imit.update_batch_size)
      imit_state, m = imit.update(imit_state, policy, demo, k_u, ctx)
      if imit.relabel:
        # What the updated reward ranks, as SAC's relabelled batches see it (arm factors
        # included): the demos' own transitions against the replay's; a reward that points
        # to the demos scores them higher.
        m = dict(m, reward_demo_mean=jnp.mean(imit.reward(imit_state, demo, ctx)),
                 reward_replay_mean=jnp.mean(imit.reward(imit_state, policy, ctx)))
      return imit_state, m
    imit_state, ms = jax.lax.scan(imitation_step, state.imitation,
                                  jax.random.split(key, sizes.disc_updates_per_period))
    return state.replace(imitation=imit_state), _mean_metrics(ms)

  def iteration(state: TrainState, _) -> tuple[TrainState, dict]:
    key, k_act, k_sac = jax.random.split(state.key, 3)
    state, fresh, stored = collect(state.replace(key=key), k_act, random_actions=False)
    state, m = sac_updates(state, k_sac)
    m["train_env_reward"] = jnp.mean(fresh.reward)   # ground-truth reward while training
    m.update(rollout.episode_sums(fresh, shard.gather(state.env_state.info["episode_length"])))
    if not imit.relabel:
      # Does the reward stored for SAC rank the envs of one step as their own reward
      # does? (With relabel the buffer holds the env reward: nothing to compare.)
      m["reward_env_corr"] = across_env_corr(stored, fresh.reward)
    return state, m

  def period(state: TrainState, expert: Transition) -> tuple[TrainState, dict]:
    state, ms = jax.lax.scan(iteration, state, None, length=sizes.iters_per_period)
    m = _mean_metrics(ms)
    if sizes.disc_updates_per_period:
      key, k_disc = jax.random.split(state.key)
      state, md = disc_updates(state.replace(key=key), expert, k_disc)
      m.update(md)
    return state, m

  def init(key: jax.Array | RunInit, expert: Transition) -> TrainState:
    factor = env_factor = None
    if isinstance(key, RunInit):   # per-run reward factors (train(reward_factors=...))
      if imit.set_reward_factor is None:
        raise ValueError(f"the {imit.name!r} reward has no per-run reward factor")
      key, factor, env_factor = key.key, key.reward_factor, key.env_reward_factor
    k_env, k_sac, k_imit, k_prefill, key = jax.random.split(key, 5)
    env_state = rollout.reset(env, shard.key(k_env), e_local)
    example = jax.tree.map(lambda x: x[0],
                           step_env(env_state, jnp.zeros((e_local, action_size)))[1])
    imitation = imit.init(k_imit, expert)
    if factor is not None:   # before the prefill: its stored rewards already carry it
      imitation = imit.set_reward_factor(imitation, factor, env_factor)
    state = TrainState(env_state=env_state,
                       replay=replay_lib.init(capacity, example),
                       sac=sac_lib.init(nets, k_sac, cfg.sac),
                       imitation=imitation,
                       key=key, env_steps=jnp.zeros((), jnp.int32))

    def prefill_one(s, k):
      return collect(s, k, random_actions=cfg.prefill_actions == "uniform")[0], None
    state, _ = jax.lax.scan(prefill_one, state, jax.random.split(k_prefill, sizes.prefill_iters))
    if sizes.disc_updates_per_period:
      key, k_disc = jax.random.split(state.key)
      state, _ = disc_updates(state.replace(key=key), expert, k_disc)
    return state

  def chunk(state: TrainState, expert: Transition) -> tuple[TrainState, dict]:
    state, ms = jax.lax.scan(lambda s, _: period(s, expert), state, None,
                             length=sizes.periods_per_chunk)
    m = rollout.episode_metrics(_mean_metrics(ms))
    m["nonfinite_params"] = count_nonfinite((state.sac, state.imitation))
    return state, m

  def evaluate(state: TrainState, key: jax.Array) -> jax.Array:
    policy = lambda obs: sac_lib.act(nets, state.sac, obs, key, deterministic=True)
    returns = rollout.evaluate(eval_env, policy, key, num_episodes=cfg.eval_episodes,
                               episode_length=cfg.env.episode_length)
    return returns[0] if isinstance(returns, tuple) else returns

  return Pipeline(init=init, chunk=chunk, evaluate=evaluate,
                  schedule=make_schedule(cfg, imit.uses_updates),
                  stages=Stages(collect=collect, sac_updates=sac_updates,
                                disc_updates=disc_updates, iteration=iteration, period=period))


# The algorithm table's entry for this learner (swil_jax/algorithms.py): every layout (the
# env layout through `ShardAxis`), per-run arm factors (`RunInit`), a replay buffer.
LEARNER = Learner("offpolicy", make_train, shard_seeds=True, shard_envs=True, arms=True,
                  replay=True)

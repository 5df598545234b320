"""Wiring of the whole pipeline into scan-compiled steps, the `train()` API and the CLI.

Data flow of one *iteration* (all E envs step once):
  policy acts -> envs step -> imitation.observe (per-env online reward state) ->
  replay insert -> G = round(E * utd_ratio) SAC updates, each on a replay batch
  relabelled by the imitation reward.
A *period* is P iterations followed by D projection-net/discriminator updates, with
P * E / D ~= DiscConfig.update_every env steps. A *chunk* is a `lax.scan` over
periods covering `log_every` env steps; it is the one jitted (and seed-vmapped)
training function. The host loop only logs, evaluates and checkpoints between
chunks. Before the first chunk, a prefill scan fills the buffer with
`learning_starts` uniformly random actions, then runs one period's discriminator
updates so that the reward has atoms.
"""
import argparse
import dataclasses
import json
import math
import os
import sys
import time
import typing
from pathlib import Path
from typing import Any, Callable, NamedTuple, Optional, Sequence

import flax
import jax
import jax.numpy as jnp
import numpy as np

from swil_jax import config as config_lib
from swil_jax import imitation as imitation_lib
from swil_jax import preempt
from swil_jax import replay as replay_lib
from swil_jax import rollout
from swil_jax import runlock
from swil_jax import sac as sac_lib
from swil_jax import sharding
from swil_jax.config import TrainConfig
from swil_jax.types import Transition

DATA_DIR = Path(os.environ.get("SWIL_DATA", Path(__file__).resolve().parent.parent / "data"))


class ConfigError(ValueError):
  """A bad configuration or command line, raised before anything is compiled."""


@flax.struct.dataclass
class TrainState:
  env_state: Any
  replay: replay_lib.ReplayState
  sac: sac_lib.SACState
  imitation: Any
  key: jax.Array
  env_steps: jax.Array   # int32, env steps taken (all envs)


@dataclasses.dataclass(frozen=True)
class Schedule:
  """Static loop sizes derived from a TrainConfig (see module docstring)."""
  num_envs: int
  grad_updates: int          # G, SAC updates per iteration
  iters_per_period: int      # P
  disc_updates: int          # D, per period
  prefill_iters: int
  periods_per_chunk: int
  num_chunks: int
  eval_every_chunks: int
  checkpoint_every_chunks: int

  @property
  def chunk_env_steps(self) -> int:
    return self.periods_per_chunk * self.iters_per_period * self.num_envs

  @property
  def prefill_env_steps(self) -> int:
    return self.prefill_iters * self.num_envs

  @property
  def total_env_steps(self) -> int:
    return self.prefill_env_steps + self.num_chunks * self.chunk_env_steps


def checkpoint_chunks(checkpoint_every: int, chunk_steps: int) -> int:
  """Chunks between checkpoints; 0 = never (checkpoint_every == 0: not even the final one)."""
  return max(1, round(checkpoint_every / chunk_steps)) if checkpoint_every else 0


def make_schedule(cfg: TrainConfig, uses_updates: bool = True) -> Schedule:
  e = cfg.num_envs
  g = max(1, round(e * cfg.utd_ratio))
  if uses_updates:
    p = max(1, round(cfg.disc.update_every / e))
    d = max(1, round(p * e / cfg.disc.update_every))
  else:
    p, d = 1, 0
  period_steps = p * e
  per_chunk = max(1, round(cfg.log_every / period_steps))
  chunk_steps = per_chunk * period_steps
  prefill = math.ceil(cfg.learning_starts / e)
  chunks = max(1, math.ceil((cfg.total_steps - prefill * e) / chunk_steps))
  return Schedule(num_envs=e, grad_updates=g, iters_per_period=p, disc_updates=d,
                  prefill_iters=prefill, periods_per_chunk=per_chunk, num_chunks=chunks,
                  eval_every_chunks=max(1, round(cfg.eval_every / chunk_steps)),
                  checkpoint_every_chunks=checkpoint_chunks(cfg.checkpoint_every, chunk_steps))


# ----------------------------------------------------------------------------- validation

def _fields(cls) -> dict[str, dataclasses.Field]:
  return {f.name: f for f in dataclasses.fields(cls)}


def config_from_dict(d: dict[str, Any], base: Optional[TrainConfig] = None) -> TrainConfig:
  """Builds a TrainConfig from a nested dict; unknown keys raise ConfigError."""
  return _replace_nested(base or TrainConfig(), d, "")


def _replace_nested(obj: Any, d: dict[str, Any], prefix: str) -> Any:
  fields = _fields(type(obj))
  hints = typing.get_type_hints(type(obj))
  changes = {}
  for k, v in d.items():
    if k not in fields:
      raise ConfigError(f"unknown config key {prefix + k!r}; valid keys here: "
                        f"{', '.join(sorted(fields))}")
    cur = getattr(obj, k)
    if dataclasses.is_dataclass(cur):
      if not isinstance(v, dict):
        raise ConfigError(f"config key {prefix + k!r} must be a mapping, got {v!r}")
      changes[k] = _replace_nested(cur, v, prefix + k + ".")
    else:
      changes[k] = _coerce(v, hints[k], prefix + k)
  return dataclasses.replace(obj, **changes)


def _coerce(v: Any, hint: Any, name: str) -> Any:
  origin = typing.get_origin(hint)
  args = typing.get_args(hint)
  if origin in (typing.Union, getattr(__import__("types"), "UnionType", None)):
    if v is None or (isinstance(v, str) and v.lower() in ("none", "null", "")):
      return None
    hint = next(a for a in args if a is not type(None))
    origin, args = typing.get_origin(hint), typing.get_args(hint)
  try:
    if origin is tuple:
      if isinstance(v, str):
        v = [x for x in v.replace("[", "").replace("]", "").split(",") if x.strip()]
      return tuple(args[0](x) for x in v)
    if hint is bool:
      if isinstance(v, str):
        if v.lower() in ("true", "1", "yes"):
          return True
        if v.lower() in ("false", "0", "no"):
          return False
        raise ValueError(v)
      return bool(v)
    if hint is int:
      f = float(v)
      if isinstance(v, bool) or not f.is_integer():
        raise ValueError(v)
      return int(f)
    if hint is float:
      return float(v)
    if hint is str:
      return str(v)
  except (TypeError, ValueError):
    raise ConfigError(f"config key {name!r}: cannot read {v!r} as {getattr(hint, '__name__', hint)}")
  return v


def validate(cfg: TrainConfig, *, seeds: int = 1, devices: Optional[Sequence[Any]] = None
             ) -> None:
  """Checks a config without compiling anything. Raises ConfigError naming the field.

  devices: what `train` will spread over (default jax.devices()); only looked at when
  cfg.shard_envs, whose size rules live in swil_jax/sharding.py.
  """
  def need(ok: bool, msg: str):
    if not ok:
      raise ConfigError(msg)

  need(cfg.env.name in config_lib.ENV_NAMES,
       f"unknown env {cfg.env.name!r}; valid: {', '.join(config_lib.ENV_NAMES)}")
  need(cfg.env.backend in config_lib.BACKENDS,
       f"unknown backend {cfg.env.backend!r}; valid: {', '.join(config_lib.BACKENDS)}")
  algos = imitation_lib.algorithms()
  need(cfg.algo in algos, f"unknown algo {cfg.algo!r}; valid: {', '.join(algos)}")
  need(cfg.reward.space in config_lib.SPACES,
       f"unknown reward.space {cfg.reward.space!r}; valid: {', '.join(config_lib.SPACES)}")
  need(cfg.disc.loss in config_lib.DISC_LOSSES,
       f"unknown disc.loss {cfg.disc.loss!r}; valid: {', '.join(config_lib.DISC_LOSSES)}")
  need(cfg.reward.rule in config_lib.REWARD_RULES,
       f"unknown reward.rule {cfg.reward.rule!r}; valid: {', '.join(config_lib.REWARD_RULES)}")
  need(cfg.reward.form in config_lib.REWARD_FORMS,
       f"unknown reward.form {cfg.reward.form!r}; valid: {', '.join(config_lib.REWARD_FORMS)}")
  need(cfg.reward.atom_weight in config_lib.ATOM_WEIGHTS,
       f"unknown reward.atom_weight {cfg.reward.atom_weight!r}; valid: "
       f"{', '.join(config_lib.ATOM_WEIGHTS)}")
  need(cfg.disc.expert_label in (0, 1),
       f"disc.expert_label must be 0 or 1, got {cfg.disc.expert_label!r}")
  need(not cfg.reward.absorbing or cfg.sac.discount < 1.0,
       f"reward.absorbing needs sac.discount < 1 (the absorbing tail is r_abs / (1 - gamma)), "
       f"got {cfg.sac.discount}")
  from swil_jax.discriminator import _ACTIVATIONS
  need(cfg.disc.activation in _ACTIVATIONS,
       f"unknown disc.activation {cfg.disc.activation!r}; valid: {', '.join(_ACTIVATIONS)}")
  need(isinstance(seeds, int) and seeds >= 1, f"seeds must be a positive integer, got {seeds!r}")
  positive = {
      "num_envs": cfg.num_envs, "total_steps": cfg.total_steps, "buffer_size": cfg.buffer_size,
      "eval_episodes": cfg.eval_episodes, "log_every": cfg.log_every,
      "eval_every": cfg.eval_every,
      "keep_checkpoints": cfg.keep_checkpoints, "num_demos": cfg.num_demos,
      "subsample": cfg.subsample, "env.episode_length": cfg.env.episode_length,
      "env.action_repeat": cfg.env.action_repeat, "sac.batch_size": cfg.sac.batch_size,
      "disc.num_slices": cfg.disc.num_slices, "disc.update_every": cfg.disc.update_every,
      "disc.batch_size": cfg.disc.batch_size, "reward.num_atoms": cfg.reward.num_atoms,
      "reward.num_cached": cfg.reward.num_cached, "sac.policy_delay": cfg.sac.policy_delay,
  }
  for name, v in positive.items():
    need(isinstance(v, int) and v >= 1, f"{name} must be a positive integer, got {v!r}")
  for name, v in {"utd_ratio": cfg.utd_ratio, "sac.policy_lr": cfg.sac.policy_lr,
                  "sac.q_lr": cfg.sac.q_lr,
                  "sac.alpha_lr": cfg.sac.q_lr if cfg.sac.alpha_lr is None else cfg.sac.alpha_lr,
                  "sac.init_alpha": cfg.sac.init_alpha, "disc.learning_rate": cfg.disc.learning_rate,
                  "sac.reward_scale": abs(cfg.sac.reward_scale)}.items():
    need(math.isfinite(v) and v > 0, f"{name} must be a positive number, got {v!r}")
  need(isinstance(cfg.checkpoint_every, int) and cfg.checkpoint_every >= 0,
       f"checkpoint_every must be a non-negative integer (0 = no checkpoints), got "
       f"{cfg.checkpoint_every!r}")
  need(cfg.learning_starts >= 0, f"learning_starts must be >= 0, got {cfg.learning_starts}")
  need(0.0 <= cfg.sac.discount <= 1.0, f"sac.discount must be in [0, 1], got {cfg.sac.discount}")
  need(0.0 < cfg.sac.tau <= 1.0, f"sac.tau must be in (0, 1], got {cfg.sac.tau}")
  need(cfg.disc.gradient_penalty >= 0.0,
       f"disc.gradient_penalty must be >= 0, got {cfg.disc.gradient_penalty}")
  need(all(h >= 1 for h in cfg.disc.hidden + cfg.sac.policy_hidden + cfg.sac.q_hidden),
       "hidden layer sizes must be positive")
  if cfg.algo in ("gail-ppo", "bc"):
    return  # no replay buffer / prefill; their learners validate their own settings
  need(cfg.buffer_size >= cfg.num_envs,
       f"buffer_size ({cfg.buffer_size}) must hold one step of all envs (num_envs={cfg.num_envs})")
  prefill = math.ceil(cfg.learning_starts / cfg.num_envs) * cfg.num_envs
  need(cfg.sac.batch_size <= cfg.buffer_size,
       f"sac.batch_size ({cfg.sac.batch_size}) is larger than buffer_size ({cfg.buffer_size})")
  need(max(cfg.sac.batch_size, cfg.disc.batch_size, cfg.reward.num_atoms) <= max(prefill, 1)
       or cfg.algo == "sac" and cfg.sac.batch_size <= max(prefill, 1),
       f"learning_starts ({cfg.learning_starts}) must fill at least one batch: sac.batch_size="
       f"{cfg.sac.batch_size}, disc.batch_size={cfg.disc.batch_size}, "
       f"reward.num_atoms={cfg.reward.num_atoms}")
  need(cfg.total_steps > prefill,
       f"total_steps ({cfg.total_steps}) must exceed the prefill of learning_starts ({prefill})")
  if cfg.algo != "sac":
    update_batch = max(cfg.disc.batch_size, cfg.reward.num_atoms)
    need(update_batch <= cfg.buffer_size,
         f"the imitation update batch max(disc.batch_size, reward.num_atoms) = {update_batch} "
         f"is larger than buffer_size ({cfg.buffer_size})")
  need(math.isfinite(cfg.reward.scale), f"reward.scale must be finite, got {cfg.reward.scale!r}")
  need(math.isfinite(cfg.sac.target_entropy_scale),
       f"sac.target_entropy_scale must be finite, got {cfg.sac.target_entropy_scale!r}")
  if getattr(cfg, "shard_envs", False):  # num_envs etc. must split evenly over the devices
    from swil_jax import sharding
    sharding.plan(cfg, seeds=seeds, devices=devices, verbose=False)
  need(cfg.sac.batch_size <= cfg.buffer_size, "sac.batch_size larger than buffer_size")


# ----------------------------------------------------------------------------- demos

class ExpertData(NamedTuple):
  transitions: Transition        # [N, ...] fixed-size device arrays
  return_mean: Optional[float]   # expert return from the demo metadata
  directory: Optional[str]


class DemoFile(NamedTuple):
  """Demos read and selected before any env is built (see `read_demos`)."""
  demos: Any                     # demos.Demos
  selected: Transition           # host arrays of the selected episodes
  directory: str


def read_demos(cfg: TrainConfig) -> Optional[DemoFile]:
  """Reads, validates and selects the run's demos; needs no env (so it runs first).

  Raises DemoError for a missing directory, missing/corrupt/truncated files, demos of
  another env, or too few episodes. The obs/action sizes are checked by `load_expert`
  once the env is built. Returns None for SAC without a demo directory.
  """
  from swil_jax import demos as demos_lib
  directory = cfg.demos or str(DATA_DIR / cfg.env.name)
  if cfg.algo == "sac" and cfg.demos is None and not os.path.isdir(directory):
    return None
  d = demos_lib.load_demos(directory, env_name=cfg.env.name)
  try:
    selected = demos_lib.select(d, cfg.num_demos, cfg.subsample, cfg.seed)
  except demos_lib.DemoError as e:
    raise demos_lib.DemoError(f"{directory} with num_demos={cfg.num_demos}, "
                              f"subsample={cfg.subsample}: {e}") from None
  return DemoFile(d, selected, directory)


def load_expert(cfg: TrainConfig, obs_size: int, action_size: int, *,
                demos: Optional[DemoFile] = None) -> ExpertData:
  """Loads (unless `demos` is given) and validates demos against the env's sizes."""
  from swil_jax import demos as demos_lib
  if demos is None:
    demos = read_demos(cfg)
  if demos is None:
    dummy = Transition(observation=np.zeros((1, obs_size), np.float32),
                       action=np.zeros((1, action_size), np.float32),
                       reward=np.zeros((1,), np.float32),
                       next_observation=np.zeros((1, obs_size), np.float32),
                       termination=np.zeros((1,), np.float32),
                       truncation=np.zeros((1,), np.float32))
    return ExpertData(dummy, None, None)
  d = demos.demos
  npz = os.path.join(demos.directory, demos_lib.DEMOS_FILE)
  for field, letter, have, want in (("observations", "O", d.observations.shape[1], obs_size),
                                    ("actions", "A", d.actions.shape[1], action_size)):
    if have != want:
      raise demos_lib.DemoError(f"{npz}: field '{field}' has {letter}={have} but the env "
                                f"{cfg.env.name} ({cfg.env.backend}) has {want}")
  return ExpertData(jax.tree.map(jnp.asarray, demos.selected), float(d.metadata["return_mean"]),
                    demos.directory)


# ----------------------------------------------------------------------------- the step

class Pipeline(NamedTuple):
  """The compiled-once functions of one run (each vmapped over seeds)."""
  init: Callable[[jax.Array, Transition], TrainState]
  chunk: Callable[[TrainState, Transition], tuple[TrainState, dict]]
  evaluate: Callable[[TrainState, jax.Array], jax.Array]
  schedule: Schedule


def _mean_metrics(m: dict) -> dict:
  return {k: jnp.mean(v) for k, v in m.items()}


def make_train(cfg: TrainConfig, env: Any, eval_env: Any, imit: imitation_lib.ImitationReward,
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
  sched = make_schedule(cfg, imit.uses_updates)
  e = cfg.num_envs
  # --- env-sharding hook (swil_jax/sharding.py); identities when axis_name is None.
  shard = sharding.ShardAxis(axis_name, axis_size)
  e_local = shard.local(e, "num_envs")
  batch_local = shard.local(cfg.sac.batch_size, "sac.batch_size")
  capacity = shard.local(cfg.buffer_size, "buffer_size")
  update_local = (shard.local(imit.update_batch_size, "the imitation update batch")
                  if sched.disc_updates else 0)
  # ---

  def ctx_for(sac_state) -> imitation_lib.PolicyContext:
    return imitation_lib.PolicyContext(
        log_prob=lambda o, a: sac_lib.policy_log_prob(nets, sac_state, o, a))

  def collect(state: TrainState, key: jax.Array, random_actions: bool) -> tuple[TrainState, Transition]:
    obs = state.env_state.obs
    if random_actions:
      action = jax.random.uniform(shard.key(key), (e_local, action_size), minval=-1.0, maxval=1.0)
    else:
      action = sac_lib.act(nets, state.sac, obs, shard.key(key), deterministic=False)
    env_state, fresh = rollout.step(env, state.env_state, action)
    everyone = shard.gather(fresh)   # all envs' transitions (== fresh when unsharded)
    imit_state, stored = imit.observe(state.imitation, everyone, ctx_for(state.sac))
    sac_state = sac_lib.update_normalizer(state.sac, everyone.observation)
    buffer = replay_lib.insert(state.replay, fresh._replace(reward=shard.own(stored)))
    return state.replace(env_state=env_state, replay=buffer, sac=sac_state, imitation=imit_state,
                         env_steps=state.env_steps + e), everyone

  def sac_updates(state: TrainState, key: jax.Array) -> tuple[TrainState, dict]:
    def one(sac_state, k):
      k_batch, k_update = jax.random.split(k)
      batch = replay_lib.sample(state.replay, shard.key(k_batch), batch_local)
      if imit.relabel:
        batch = batch._replace(reward=imit.reward(state.imitation, batch, ctx_for(sac_state)))
      sac_state, m = sac_lib.update(nets, sac_state, batch, shard.key(k_update), cfg.sac,
                                    axis_name=shard.reduce_axis)
      r = shard.gather(batch.reward)
      m = dict(m, reward_mean=jnp.mean(r), reward_std=jnp.std(r),
               reward_min=jnp.min(r), reward_max=jnp.max(r))
      return sac_state, m
    sac_state, ms = jax.lax.scan(one, state.sac, jax.random.split(key, sched.grad_updates))
    return state.replace(sac=sac_state), _mean_metrics(ms)

  def disc_updates(state: TrainState, expert: Transition, key: jax.Array) -> tuple[TrainState, dict]:
    from swil_jax import demos as demos_lib
    ctx = ctx_for(state.sac)

    def one(imit_state, k):
      k_p, k_e, k_u = jax.random.split(k, 3)
      policy = shard.gather(replay_lib.sample(state.replay, shard.key(k_p), update_local))
      demo = demos_lib.sample_expert(expert, k_e, imit.update_batch_size)
      return imit.update(imit_state, policy, demo, k_u, ctx)
    imit_state, ms = jax.lax.scan(one, state.imitation, jax.random.split(key, sched.disc_updates))
    return state.replace(imitation=imit_state), _mean_metrics(ms)

  def iteration(state: TrainState, _) -> tuple[TrainState, dict]:
    key, k_act, k_sac = jax.random.split(state.key, 3)
    state, fresh = collect(state.replace(key=key), k_act, random_actions=False)
    state, m = sac_updates(state, k_sac)
    m["train_env_reward"] = jnp.mean(fresh.reward)   # ground-truth reward while training
    return state, m

  def period(state: TrainState, expert: Transition) -> tuple[TrainState, dict]:
    state, ms = jax.lax.scan(iteration, state, None, length=sched.iters_per_period)
    m = _mean_metrics(ms)
    if sched.disc_updates:
      key, k_disc = jax.random.split(state.key)
      state, md = disc_updates(state.replace(key=key), expert, k_disc)
      m.update(md)
    return state, m

  def init(key: jax.Array, expert: Transition) -> TrainState:
    k_env, k_sac, k_imit, k_prefill, key = jax.random.split(key, 5)
    env_state = rollout.reset(env, shard.key(k_env), e_local)
    example = jax.tree.map(lambda x: x[0],
                           rollout.step(env, env_state, jnp.zeros((e_local, action_size)))[1])
    state = TrainState(env_state=env_state,
                       replay=replay_lib.init(capacity, example),
                       sac=sac_lib.init(nets, k_sac, cfg.sac),
                       imitation=imit.init(k_imit, expert),
                       key=key, env_steps=jnp.zeros((), jnp.int32))

    def prefill_one(s, k):
      return collect(s, k, random_actions=True)[0], None
    state, _ = jax.lax.scan(prefill_one, state, jax.random.split(k_prefill, sched.prefill_iters))
    if sched.disc_updates:
      key, k_disc = jax.random.split(state.key)
      state, _ = disc_updates(state.replace(key=key), expert, k_disc)
    return state

  def chunk(state: TrainState, expert: Transition) -> tuple[TrainState, dict]:
    state, ms = jax.lax.scan(lambda s, _: period(s, expert), state, None,
                             length=sched.periods_per_chunk)
    m = _mean_metrics(ms)
    leaves = jax.tree.leaves((state.sac, state.imitation))
    m["nonfinite_params"] = sum(jnp.sum(~jnp.isfinite(x)) for x in leaves
                                if jnp.issubdtype(x.dtype, jnp.floating))
    return state, m

  def evaluate(state: TrainState, key: jax.Array) -> jax.Array:
    policy = lambda obs: sac_lib.act(nets, state.sac, obs, key, deterministic=True)
    returns = rollout.evaluate(eval_env, policy, key, num_episodes=cfg.eval_episodes,
                               episode_length=cfg.env.episode_length)
    return returns[0] if isinstance(returns, tuple) else returns

  return Pipeline(init=init, chunk=chunk, evaluate=evaluate, schedule=sched)


def compile_pipeline(p: Pipeline, *, mesh: Optional[jax.sharding.Mesh] = None) -> Pipeline:
  """jit(vmap(.)) over a leading seed axis; the expert data is shared (not vmapped).

  mesh: a 1-D "seeds" mesh (swil_jax/sharding.py) to split the seed axis over its
  devices (keys, state and outputs sharded, expert replicated); None: one device.
  """
  if mesh is not None:
    return sharding.jit_seed_sharded(p, mesh)
  return Pipeline(
      init=jax.jit(jax.vmap(p.init, in_axes=(0, None))),
      chunk=jax.jit(jax.vmap(p.chunk, in_axes=(0, None)), donate_argnums=0),
      evaluate=jax.jit(jax.vmap(p.evaluate, in_axes=(0, 0))),
      schedule=p.schedule)


# ----------------------------------------------------------------------------- train()

class TrainResult(NamedTuple):
  state: TrainState           # final state, leading seed axis
  policy_params: Any          # SAC policy params (+ normalizer) per seed
  metrics: list[dict]         # one entry per log interval (as in metrics.jsonl)
  eval_returns: np.ndarray    # [seeds, eval_episodes] of the final evaluation
  normalized_return: Optional[np.ndarray]  # [seeds] mean return / expert return
  schedule: Schedule


class TrainingDiverged(RuntimeError):
  """NaN/inf in losses, params or rewards."""


def _seed_keys(seed: int, seeds: int) -> tuple[jax.Array, jax.Array]:
  """Seed i of a sweep is seed `seed + i`: a single run with that seed is identical."""
  base = [jax.random.key(seed + i) for i in range(seeds)]
  return (jnp.stack([jax.random.fold_in(k, 0) for k in base]),
          jnp.stack([jax.random.fold_in(k, 1) for k in base]))


def _ppo_pipeline():
  from swil_jax import ppo
  return ppo.make_pipeline


def _bc_pipeline():
  from swil_jax import bc
  return bc.make_pipeline


# Algorithms with their own learner instead of SAC's scan (make_pipeline factories).
ON_POLICY: dict[str, Callable[[], Callable[..., Pipeline]]] = {
    "gail-ppo": _ppo_pipeline, "bc": _bc_pipeline}


def train(cfg: TrainConfig, *, seeds: int = 1, out_dir: Optional[str] = None,
          resume: bool = False, progress: bool = False, stop_after_chunks: Optional[int] = None,
          wandb: bool = False, devices: Optional[Sequence[Any]] = None) -> TrainResult:
  """Trains `seeds` seeds of `cfg` in one vmapped program.

  Args:
    cfg: the run's configuration.
    seeds: number of seeds vmapped together; seed i of the sweep is seed cfg.seed + i
      (the same as a single run with that seed).
    out_dir: run directory (config.json, metrics.jsonl, tb/, checkpoints/, policy/,
      summary.json). Refuses an existing non-empty directory unless `resume`.
    resume: continue from the newest readable checkpoint in out_dir.
    progress: print a progress line (env steps/s, latest eval return) to stderr.
    stop_after_chunks: stop (as if killed) after this many chunks; for tests.
    devices: the devices to spread over (default jax.devices(), all hosts); the
      layout follows cfg.shard_seeds / cfg.shard_envs (swil_jax/sharding.py).
  Returns:
    TrainResult with final state, per-seed policy params, metrics and final eval.
  Raises:
    preempt.TrainingStopped: a SIGTERM or SIGINT came (handled while this runs, in the
      main thread of a one-process run): the chunk in flight was finished, logged and
      checkpointed (unless checkpoint_every=0); `resume=True` continues exactly
      (docs/cluster.md).
    checkpoint.DiskFull: a write to out_dir met a full disk; what was written is intact.
    runlock.RunDirLocked: another live process is training into out_dir (its lock,
      swil_jax/runlock.py); nothing was touched.
  """
  # Multi-process runs keep the default handlers: processes that saw the signal at different
  # chunk boundaries would wait on each other's collectives (and they have no --out).
  # The run directory's lock (if any) is held until this returns or raises.
  with preempt.StopOnSignal(enabled=jax.process_count() == 1) as stop, \
       runlock.RunLock() as lock:
    return _train_impl(cfg, seeds=seeds, out_dir=out_dir, resume=resume, progress=progress,
                       stop_after_chunks=stop_after_chunks, wandb=wandb, devices=devices,
                       stop=stop, lock=lock)


def _train_impl(cfg: TrainConfig, *, seeds: int, out_dir: Optional[str], resume: bool,
                progress: bool, stop_after_chunks: Optional[int], wandb: bool,
                devices: Optional[Sequence[Any]], stop: preempt.StopOnSignal,
                lock: runlock.RunLock) -> TrainResult:
  from swil_jax import runlog
  validate(cfg, seeds=seeds, devices=devices)
  if out_dir:
    if jax.process_count() > 1:   # multi-host (swil_jax/sharding.py, docs/multihost.md)
      raise ConfigError(f"a run directory (--out) in a {jax.process_count()}-process run is not "
                        "supported yet: every process would write it; run without --out")
    lock.acquire(out_dir, resume=resume)   # another live trainer on out_dir: RunDirLocked
    runlog.check_run_dir(out_dir, resume=resume)
  demo_file = read_demos(cfg)   # file errors before the env build (~30 s for MJX on CPU)
  env = rollout.make_env(cfg.env)
  obs_size, action_size = rollout.obs_size(env), rollout.action_size(env)
  expert = load_expert(cfg, obs_size, action_size, demos=demo_file)
  imit = imitation_lib.make(cfg.algo, cfg, obs_size, action_size)
  run = runlog.RunDir(out_dir, cfg=cfg, seeds=seeds, resume=resume, wandb=wandb) if out_dir else None
  layout = sharding.plan(cfg, seeds=seeds, devices=devices)   # device layout
  if cfg.algo in ON_POLICY:  # own learners (PPO, BC): same Pipeline shape, one device
    layout = sharding.Layout("single")
    pipe = compile_pipeline(ON_POLICY[cfg.algo]()(cfg, env, env, imit))
  else:
    pipe = layout.pipeline(cfg, env, env, imit)
  experts = layout.replicate(expert.transitions)
  sched = pipe.schedule
  train_keys, eval_keys = _seed_keys(cfg.seed, seeds)

  t0 = time.time()
  state, start_chunk, lines = None, 0, []
  if run is not None and resume:
    # An abstract template (eval_shape): restoring runs no init program.
    restored = run.checkpointer.restore_latest(jax.eval_shape(pipe.init, train_keys, experts))
    if restored is None:   # killed before the first checkpoint: start over
      lines = run.truncate_metrics(0)
    else:
      _, state, meta = restored
      state = layout.place_state(state)
      start_chunk = int(meta["chunk"])
      lines = run.truncate_metrics(int(meta["env_steps"]))
      if [m.get("chunk") for m in lines] != list(range(1, start_chunk + 1)):
        import warnings
        warnings.warn(f"{run.metrics_path} holds chunks {[m.get('chunk') for m in lines]} "
                      f"but the checkpoint is at chunk {start_chunk}: its curve has gaps")
    run.log_event({"resumed": True, "resumed_from_chunk": start_chunk,
                   "env_steps": int(meta["env_steps"]) if restored else 0})
  if state is None:
    state = pipe.init(train_keys, experts)
  jax.block_until_ready(state)
  if run is not None:   # for the disk-full messages
    run.state_bytes = runlog.state_bytes(state)
  init_time = time.time() - t0
  t0 = time.time()
  chunk_fn = pipe.chunk.lower(state, experts).compile()
  compile_time = time.time() - t0

  bar = runlog.Progress(sched.total_env_steps, enabled=progress)
  last_eval = None
  returns = None
  done = start_chunk   # chunks finished: the state's chunk boundary
  for c in range(start_chunk, sched.num_chunks):
    if stop_after_chunks is not None and c >= stop_after_chunks:
      break
    if stop.requested:   # a SIGTERM/SIGINT came during the previous chunk (or before)
      break
    t_chunk = time.time()
    state, m = chunk_fn(state, experts)
    m = jax.device_get(m)
    elapsed = time.time() - t_chunk
    env_steps = int(np.asarray(sharding.to_host(state.env_steps)).reshape(-1)[0])
    line = {"chunk": c + 1, "env_steps": env_steps,
            "steps_per_sec": sched.chunk_env_steps * seeds / elapsed,
            "chunk_seconds": elapsed}
    for k, v in m.items():
      v = np.asarray(v, np.float64)
      line[k] = float(np.mean(v))
      line[k + "_per_seed"] = v.tolist()
    bad, bad_seeds = [], set()
    for k, v in m.items():
      v = np.asarray(v).reshape(seeds, -1)
      flags = (v > 0) if k == "nonfinite_params" else ~np.isfinite(v)
      if np.any(flags):
        bad.append("params" if k == "nonfinite_params" else k)
        bad_seeds.update(np.nonzero(flags.any(axis=1))[0].tolist())
    final = c + 1 == sched.num_chunks
    if (c + 1) % sched.eval_every_chunks == 0 or final:
      keys = jax.vmap(jax.random.fold_in, in_axes=(0, None))(eval_keys, c + 1)
      returns = np.asarray(jax.device_get(pipe.evaluate(state, keys)))
      line["eval_return_mean"] = float(returns.mean())
      line["eval_return_per_seed"] = returns.mean(axis=1).tolist()
      line["eval_return_std_per_seed"] = returns.std(axis=1).tolist()
      if not np.all(np.isfinite(returns)):
        bad.append("eval_return")
        bad_seeds.update(np.nonzero(~np.isfinite(returns).all(axis=1))[0].tolist())
      if expert.return_mean:
        norm = returns.mean(axis=1) / expert.return_mean
        line["normalized_return_per_seed"] = norm.tolist()
        line["normalized_return_mean"] = float(norm.mean())
      last_eval = line["eval_return_mean"]
    if bad:
      kept = run.checkpointer.steps() if run is not None else []
      msg = (f"training diverged at env step {env_steps} (chunk {c + 1}, env steps "
             f"{env_steps - sched.chunk_env_steps}-{env_steps}): non-finite {', '.join(bad)} "
             f"in seed index {', '.join(map(str, sorted(bad_seeds)))}; nothing was logged or "
             "checkpointed for this chunk; last good checkpoint: "
             + (f"chunk {kept[-1]} ({run.checkpointer.directory}/{kept[-1]})" if kept else
                "none" if run is not None else "none (no run directory)"))
      if run is not None:
        run.log_event({"diverged": msg, "env_steps": env_steps})
      raise TrainingDiverged(msg)
    lines.append(line)
    if run is not None:
      run.append_metrics(line)
      if sched.checkpoint_every_chunks and ((c + 1) % sched.checkpoint_every_chunks == 0 or final):
        run.checkpointer.save(c + 1, state, {"chunk": c + 1, "env_steps": env_steps})
    done = c + 1
    bar.update(env_steps, line["steps_per_sec"], last_eval)
  bar.close()
  if stop.requested and done < sched.num_chunks:
    _stop_at_boundary(stop, run, state, done, sched)   # raises TrainingStopped
  if returns is None and start_chunk >= sched.num_chunks:
    # Resumed a finished run (e.g. killed while saving the policy): redo its final eval.
    keys = jax.vmap(jax.random.fold_in, in_axes=(0, None))(eval_keys, sched.num_chunks)
    returns = np.asarray(jax.device_get(pipe.evaluate(state, keys)))

  sac_state = state.sac
  policy_params = sharding.host_view({"policy": sac_state.policy_params,
                                       "normalizer": sac_state.normalizer})
  norm = (returns.mean(axis=1) / expert.return_mean
          if returns is not None and expert.return_mean else None)
  result = TrainResult(state=state, policy_params=policy_params, metrics=lines,
                       eval_returns=returns, normalized_return=norm, schedule=sched)
  if run is not None and (stop_after_chunks is None or stop_after_chunks >= sched.num_chunks):
    run.finish(result, init_time=init_time, compile_time=compile_time, expert=expert, obs_size=obs_size,
               action_size=action_size)
  return result


def _stop_at_boundary(stop: preempt.StopOnSignal, run: Any, state: TrainState, done: int,
                      sched: Schedule) -> None:
  """Checkpoints chunk boundary `done` (if not saved yet), logs it, raises TrainingStopped.

  Its metrics line is already written. With checkpoint_every=0 nothing is saved and the
  message says that `--resume` starts over.
  """
  from swil_jax.runlog import resume_command
  env_steps = int(np.asarray(sharding.to_host(state.env_steps)).reshape(-1)[0])
  where = f"stopped by {stop.name} at chunk {done}/{sched.num_chunks} (env step {env_steps})"
  saved = run is not None and sched.checkpoint_every_chunks > 0
  if run is None:
    msg = f"{where}; nothing was saved (no run directory)"
  elif not saved:
    msg = (f"{where}; checkpoint_every=0 keeps no checkpoints, so this progress is lost: "
           f"`{resume_command(run.path)}` starts over")
  else:
    if done and done not in run.checkpointer.steps():
      run.checkpointer.save(done, state, {"chunk": done, "env_steps": env_steps})
    what = (f"checkpoint {run.checkpointer.directory}/{done}" if done else
            "no chunk had finished, nothing to save")
    msg = f"{where}: {what}; resume with: {resume_command(run.path)}"
  if run is not None:
    run.log_event({"stopped": stop.name, "chunk": done, "env_steps": env_steps,
                   "checkpoint": done if saved and done else None})
  raise preempt.TrainingStopped(msg, signum=stop.signum, chunk=done, progress_saved=saved)


# ----------------------------------------------------------------------------- CLI

PRESETS: dict[str, dict[str, Any]] = {
    # GPU presets: the paper's settings (1M steps, UTD 1, batch 256, K = 10, disc every 100
    # env steps, SxA) with 128 parallel envs on MJX.
    "ant": {"env": {"name": "ant"}, "num_envs": 128},
    "halfcheetah": {"env": {"name": "halfcheetah"}, "num_envs": 128},
    "hopper": {"env": {"name": "hopper"}, "num_envs": 128},
    "humanoid": {"env": {"name": "humanoid"}, "num_envs": 128},
    "walker2d": {"env": {"name": "walker2d"}, "num_envs": 128},
    # GPU table runs (experiments/table1.py --preset fast): the paper's replay ratio
    # (UTD 1 x batch 256 = 256 samples per env step) as UTD 0.25 x batch 1024, i.e. 4x
    # fewer sequential SAC updates; eval every 100k steps.
    "fast": {"utd_ratio": 0.25, "sac": {"batch_size": 1024}, "eval_every": 100_000},
    # The SWIL authors' pipeline (REFERENCES.md, iov9000/leanrl at 0f6d888): BCE surrogate
    # with expert labelled 0, one bounded (tanh) projection, right-neighbour reward with
    # 1/n atom weights computed once at collection and stored, no reward standardization,
    # alpha at the q lr, actor every 2nd SAC update, UTD 1.
    "authors": {"disc": {"loss": "bce", "expert_label": 0, "bounded": True, "num_slices": 1},
                "reward": {"rule": "right", "atom_weight": "1/n", "relabel": False,
                           "standardize": False},
                "sac": {"alpha_lr": None, "policy_delay": 2}, "utd_ratio": 1.0},
    # CPU-sized: finishes in minutes on 2 cores and shows learning.
    "cpu": {"env": {"backend": "positional"}, "num_envs": 16, "total_steps": 60_000,
            "utd_ratio": 0.25, "learning_starts": 2_000, "buffer_size": 100_000,
            "log_every": 4_000, "eval_every": 8_000, "checkpoint_every": 20_000,
            "eval_episodes": 4},
}


def _merge(a: dict, b: dict) -> dict:
  out = dict(a)
  for k, v in b.items():
    out[k] = _merge(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
  return out


def _add_flags(parser: argparse.ArgumentParser, cls: type, prefix: str = "") -> None:
  hints = typing.get_type_hints(cls)
  default = cls()
  for f in dataclasses.fields(cls):
    val = getattr(default, f.name)
    if dataclasses.is_dataclass(val):
      _add_flags(parser, type(val), prefix + f.name + ".")
      continue
    name = prefix + f.name
    hint = hints[f.name]
    shown = ",".join(map(str, val)) if isinstance(val, tuple) else val
    parser.add_argument("--" + name, dest=name, default=argparse.SUPPRESS,
                        metavar=getattr(hint, "__name__", "VALUE").upper(),
                        help=f"(default {shown!s})")


def _unflatten(flat: dict[str, Any]) -> dict[str, Any]:
  out: dict[str, Any] = {}
  for k, v in flat.items():
    parts = k.split(".")
    d = out
    for p in parts[:-1]:
      d = d.setdefault(p, {})
    d[parts[-1]] = v
  return out


def build_parser() -> argparse.ArgumentParser:
  p = argparse.ArgumentParser(
      prog="python -m swil_jax.train",
      description="Train SWIL (or a baseline) on a Brax env; every config field is a flag.")
  p.add_argument("--env", dest="env.name", default=argparse.SUPPRESS,
                 help=f"env name: {', '.join(config_lib.ENV_NAMES)}")
  p.add_argument("--backend", dest="env.backend", default=argparse.SUPPRESS,
                 help=f"physics backend: {', '.join(config_lib.BACKENDS)} (default mjx)")
  p.add_argument("--preset", default=None,
                 help=f"named overrides applied after the env preset: {', '.join(PRESETS)}")
  p.add_argument("--seeds", type=int, default=1, help="number of seeds vmapped in one program")
  p.add_argument("--out", default=None, help="run directory")
  p.add_argument("--resume", action="store_true", help="continue from the latest checkpoint in --out")
  p.add_argument("--config", default=None, help="JSON file with (nested) config overrides")
  p.add_argument("--wandb", action="store_true", help="also log to Weights & Biases (if installed)")
  p.add_argument("--no-progress", action="store_true", help="no progress bar")
  p.add_argument("--distributed", action="store_true",
                 help="multi-process run: jax.distributed.initialize() (auto-detects SLURM/OMPI; "
                      "also done when JAX_COORDINATOR_ADDRESS, JAX_NUM_PROCESSES, JAX_PROCESS_ID "
                      "are set); see docs/multihost.md")
  _add_flags(p, TrainConfig)
  return p


def config_from_args(ns: argparse.Namespace) -> TrainConfig:
  flat = {k: v for k, v in vars(ns).items()
          if k not in ("preset", "seeds", "out", "resume", "config", "wandb", "no_progress",
                       "distributed")}
  explicit = _unflatten(flat)
  env_name = explicit.get("env", {}).get("name", TrainConfig().env.name)
  merged = PRESETS.get(env_name, {})
  if ns.preset is not None:
    if ns.preset not in PRESETS:
      raise ConfigError(f"unknown preset {ns.preset!r}; valid: {', '.join(PRESETS)}")
    merged = _merge(merged, PRESETS[ns.preset])
  if ns.config:
    try:
      with open(ns.config) as f:
        merged = _merge(merged, json.load(f))
    except (OSError, json.JSONDecodeError) as e:
      raise ConfigError(f"cannot read --config {ns.config}: {e}")
  return config_from_dict(_merge(merged, explicit))


# Flags that are not config fields (config flags are only in the namespace when given).
_CLI_ONLY = ("preset", "seeds", "out", "resume", "config", "wandb", "no_progress", "distributed")


def main(argv: Optional[Sequence[str]] = None) -> int:
  parser = build_parser()
  ns = parser.parse_args(argv)
  try:
    sharding.maybe_initialize_distributed(force=ns.distributed)
  except (ValueError, RuntimeError) as e:
    parser.exit(2, f"error: {e}\n")
  try:
    if ns.resume:
      if not ns.out:
        raise ConfigError("--resume needs --out (the run directory to continue)")
      argv_list = list(sys.argv[1:] if argv is None else argv)
      extra = [k for k in vars(ns) if k not in _CLI_ONLY]
      extra += [k for k in ("preset", "config") if getattr(ns, k) is not None]
      extra += ["seeds"] if any(a.split("=")[0] == "--seeds" for a in argv_list) else []
      if extra:
        raise ConfigError(f"--resume continues {ns.out} with its stored config.json; drop "
                          f"{', '.join('--' + k for k in extra)}")
      cfg_path = Path(ns.out) / "config.json"
      if not cfg_path.exists():
        raise ConfigError(f"--resume: {cfg_path} does not exist (nothing to resume)")
      try:
        stored = json.loads(cfg_path.read_text())
        cfg, seeds = config_from_dict(stored["config"]), int(stored["seeds"])
      except (OSError, ValueError, KeyError, TypeError) as e:
        if isinstance(e, ConfigError):
          raise
        raise ConfigError(f"--resume: cannot read {cfg_path}: {type(e).__name__}: {e}")
    else:
      cfg = config_from_args(ns)
      seeds = ns.seeds
    validate(cfg, seeds=seeds)
  except ConfigError as e:
    parser.exit(2, f"error: {e}\n")
  from swil_jax.checkpoint import CheckpointError, DiskFull
  from swil_jax.demos import DemoError
  from swil_jax.runlog import resume_command
  try:
    result = train(cfg, seeds=seeds, out_dir=ns.out, resume=ns.resume,
                   progress=not ns.no_progress, wandb=ns.wandb)
  except (ConfigError, FileExistsError, DemoError, CheckpointError) as e:
    parser.exit(2, f"error: {e}\n")
  except TrainingDiverged as e:
    print(f"error: {e}", file=sys.stderr)
    return 3
  except DiskFull as e:   # exit codes: docs/cluster.md
    started = ns.out and (Path(ns.out) / "config.json").exists()
    # One write, on a line of its own: orbax's threads may still print tracebacks.
    sys.stderr.write(f"\nerror: {e}\nfree space, then " + (
        f"continue with: {resume_command(ns.out)}\n" if started else
        "run the same command again\n"))
    return 4
  except preempt.TrainingStopped as e:
    sys.stderr.write(f"\n{e}\n")
    return e.exit_code
  summary = {"eval_return_mean_per_seed": result.eval_returns.mean(axis=1).tolist()}
  if result.normalized_return is not None:
    summary["normalized_return_per_seed"] = result.normalized_return.tolist()
  print(json.dumps(summary))
  return 0


if __name__ == "__main__":
  # Run the imported module's main: under `python -m`, this file is also `__main__`, whose
  # ConfigError would be another class than the one other modules raise.
  from swil_jax import train as _train
  sys.exit(_train.main())

"""Spreading a run over devices (and hosts) with JAX SPMD.

Two layouts, chosen by `plan` from `TrainConfig.shard_seeds` / `shard_envs`:

* **Seeds** (`shard_seeds`, the default when seeds % devices == 0): the seed-vmapped
  program of `compile_pipeline` is jitted with `NamedSharding`s that split the
  leading seed axis of the keys, the state and the outputs over a 1-D mesh
  ("seeds"); the expert data is replicated. GSPMD partitions the batched program
  along that axis, so each device runs seeds / devices seeds and no state crosses
  devices (the compiled chunk's only collectives are the all-gathers of the [S]
  metrics the host reads). Seed i is the same computation as on one device; the
  numbers match to float rounding (XLA compiles the batch of S / devices seeds
  differently from the batch of S; measured in tests/test_sharding.py: 2e-8
  relative in the losses after 200 env steps under x64, whose params stay float32).

* **Envs** (`shard_envs`): ONE seed's E parallel envs are split over a 1-D mesh
  ("envs") with `shard_map`. Each of the n devices
    - steps E / n envs with its own PRNG stream (the run's key folded with the
      device index),
    - keeps its own FIFO replay shard of buffer_size / n slots, filled only by its
      envs,
    - draws its own SAC batch of sac.batch_size / n transitions from its shard, so a
      gradient step still sees sac.batch_size transitions in total,
    - computes SAC gradients on that batch and averages them with `pmean` over
      "envs" (`sac.update(..., axis_name=...)`), so the SAC state stays identical on
      all devices;
  while the small, shared parts run replicated on identical inputs: the transitions
  just collected are all-gathered (in global env order) for the observation
  normalizer and the imitation reward's `observe`, and the imitation update
  (projection net / discriminator and SWIL's atoms) runs on the all-gather of the
  per-device replay samples (imitation update batch / n from each shard) with the
  same expert batch everywhere. Seeds, if several, are vmapped inside each device.

What "same results" means for the env layout. It is the same algorithm as one
device with a different sampling scheme and other random numbers, not the same
numbers: the union of the n replay shards holds the same most recent transitions as
one buffer_size ring (each shard holds the same number of iterations of its own
envs), but a batch is a stratified draw (sac.batch_size / n from each shard) rather
than sac.batch_size uniform draws from the union, and the PRNG streams differ. What
is exact, and tested:
  - with one device under `shard_map` the program is the plain one (collectives
    over one device are skipped, device keys are the plain keys), so a run equals
    the unsharded run bitwise;
  - with n devices it equals, to float rounding (1e-15 for SAC with float64
    params; ~1e-7 with flax's float32 params), the same n-shard program run on ONE
    device with `jax.vmap(..., axis_name="envs")` over the shard axis: a gradient step is the gradient of the SAC loss on the
    concatenation of the per-device batches (the losses are batch means, so the mean
    of per-device gradients is that gradient), and the imitation update is the
    unsharded update on the concatenated sample;
  - the SAC and imitation states (and every metric) are bitwise identical on all
    devices after training.

Multi-host: `maybe_initialize_distributed` calls `jax.distributed.initialize()`;
meshes are built over `jax.devices()`, the global device list, so both layouts span
all hosts; host values enter as global arrays (`put`) and are read back with
`to_host`. See docs/multihost.md.

Global layout of the env-sharded state (S seeds, E envs, n devices):
  env_state leaves [S, E, ...] split on axis 1 (device d holds envs d*E/n ...);
  replay leaves [S, n, buffer_size / n, ...] and position / size [S, n]: one
    independent ring per device, split on axis 1;
  everything else (SAC, imitation, key, env_steps) replicated.
"""
import dataclasses
import os
import sys
from typing import Any, Callable, Optional, Sequence

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec as P

from swil_jax.config import ConfigError
from swil_jax.pipeline import Algorithm, Pipeline, PipelineBuilder, TrainState

SEED_AXIS = "seeds"
ENV_AXIS = "envs"
MODES = ("single", "seeds", "envs")

# Environment variables that make the CLI call jax.distributed.initialize().
DISTRIBUTED_ENV = ("JAX_COORDINATOR_ADDRESS", "JAX_NUM_PROCESSES", "JAX_PROCESS_ID")


# ----------------------------------------------------------------------------- hosts

def distributed_requested(env: Optional[dict[str, str]] = None) -> bool:
  """True when all of JAX_COORDINATOR_ADDRESS / JAX_NUM_PROCESSES / JAX_PROCESS_ID are set."""
  env = os.environ if env is None else env
  present = [k for k in DISTRIBUTED_ENV if env.get(k)]
  if present and len(present) != len(DISTRIBUTED_ENV):
    missing = [k for k in DISTRIBUTED_ENV if k not in present]
    raise ValueError(f"multi-process launch needs all of {', '.join(DISTRIBUTED_ENV)}; "
                     f"{', '.join(present)} set but {', '.join(missing)} missing")
  return bool(present)


def maybe_initialize_distributed(force: bool = False) -> bool:
  """Starts multi-process JAX if asked; call before anything touches a device.

  Args:
    force: initialize even without the JAX_* variables (`--distributed`): JAX then
      auto-detects the cluster (SLURM, Open MPI, Kubernetes, Cloud TPU).

  Returns:
    True when this process is part of a multi-process run (already initialized or
    initialized now), False when nothing was asked (a single process).

  Raises:
    ValueError: only some of the JAX_* variables are set, or one is not an integer.
    RuntimeError: `force` without the variables and no cluster JAX can detect.
  """
  explicit = distributed_requested()
  if not (force or explicit):
    return False
  is_init = getattr(jax.distributed, "is_initialized", None)
  if is_init is not None and is_init():
    return True
  if explicit:
    try:
      num, pid = int(os.environ["JAX_NUM_PROCESSES"]), int(os.environ["JAX_PROCESS_ID"])
    except ValueError:
      raise ValueError("JAX_NUM_PROCESSES and JAX_PROCESS_ID must be integers, got "
                       f"{os.environ['JAX_NUM_PROCESSES']!r} and {os.environ['JAX_PROCESS_ID']!r}")
    if not 0 <= pid < num:
      raise ValueError(f"JAX_PROCESS_ID ({pid}) must be in [0, JAX_NUM_PROCESSES={num})")
    jax.distributed.initialize(coordinator_address=os.environ["JAX_COORDINATOR_ADDRESS"],
                               num_processes=num, process_id=pid)
  else:
    try:
      jax.distributed.initialize()
    except (ValueError, RuntimeError) as e:
      raise RuntimeError(
          "--distributed: JAX found no cluster to join (it auto-detects SLURM, Open MPI, "
          "Kubernetes and Cloud TPU); set JAX_COORDINATOR_ADDRESS, JAX_NUM_PROCESSES and "
          f"JAX_PROCESS_ID instead. JAX said: {e}") from e
  return True


def put(tree: Any, sharding: jax.sharding.Sharding) -> Any:
  """Places a host (or single-device) pytree as global arrays with `sharding`.

  Every process must pass the same values (they are the global array). Typed PRNG
  keys keep their type. With one process this is `jax.device_put`.
  """
  if jax.process_count() == 1:
    return jax.device_put(tree, sharding)

  def to_global(x):
    if isinstance(x, jax.Array) and not x.is_fully_addressable:
      return x                                        # already a global array
    if jnp.issubdtype(x.dtype, jax.dtypes.prng_key):
      data = to_global(jax.random.key_data(x))
      return jax.random.wrap_key_data(data, impl=jax.random.key_impl(x))
    value = np.asarray(x)
    return jax.make_array_from_callback(value.shape, sharding, lambda index: value[index])
  return jax.tree.map(to_global, tree)


def to_host(tree: Any) -> Any:
  """numpy copy of a pytree of (possibly multi-host) global arrays, on every process."""
  def to_numpy(x):
    if isinstance(x, jax.Array) and not x.is_fully_addressable and not x.is_fully_replicated:
      from jax.experimental import multihost_utils
      if jnp.issubdtype(x.dtype, jax.dtypes.prng_key):
        return jax.random.wrap_key_data(to_numpy(jax.random.key_data(x)),
                                        impl=jax.random.key_impl(x))
      return np.asarray(multihost_utils.process_allgather(x, tiled=True))
    if isinstance(x, jax.Array) and jnp.issubdtype(x.dtype, jax.dtypes.prng_key):
      return x
    return np.asarray(jax.device_get(x))
  return jax.tree.map(to_numpy, tree)


def host_view(tree: Any) -> Any:
  """`tree` itself with one process; its `to_host` copy in a multi-process run."""
  return tree if jax.process_count() == 1 else to_host(tree)


# ----------------------------------------------------------------------------- meshes

def make_mesh(axis: str, devices: Optional[Sequence[jax.Device]] = None) -> Mesh:
  """A 1-D mesh named `axis` over `devices` (default: all devices of all hosts).

  The axis type is left Auto (GSPMD propagation), not jax.make_mesh's Explicit.
  """
  devices = list(jax.devices() if devices is None else devices)
  if not devices:
    raise ValueError("make_mesh needs at least one device")
  return Mesh(np.array(devices, dtype=object), (axis,))


@dataclasses.dataclass(frozen=True)
class Layout:
  """How one run is placed: `mode` in MODES and its mesh (None for "single")."""
  mode: str
  mesh: Optional[Mesh] = None
  note: Optional[str] = None     # why a requested layout was not used

  def __post_init__(self):
    if self.mode not in MODES:
      raise ValueError(f"unknown layout mode {self.mode!r}; valid: {', '.join(MODES)}")
    if (self.mesh is None) != (self.mode == "single"):
      raise ValueError(f"layout {self.mode!r} needs " + ("no mesh" if self.mode == "single"
                                                           else "a mesh"))

  @property
  def num_devices(self) -> int:
    return 1 if self.mesh is None else self.mesh.size

  def replicated(self) -> Optional[NamedSharding]:
    return None if self.mesh is None else NamedSharding(self.mesh, P())

  def replicate(self, tree: Any) -> Any:
    """The expert data (or any host pytree) copied to every device of the mesh."""
    return tree if self.mesh is None else put(tree, self.replicated())

  def state_shardings(self) -> Any:
    """The NamedSharding of the train state (a TrainState prefix for "envs")."""
    if self.mode == "seeds":
      return NamedSharding(self.mesh, P(SEED_AXIS))
    if self.mode == "envs":
      return env_state_shardings(self.mesh)
    return None

  def place_state(self, state: Any) -> Any:
    """Puts a (restored, host-side) train state into this layout."""
    if self.mesh is None:
      return state
    shardings = self.state_shardings()
    if isinstance(shardings, NamedSharding):
      return put(state, shardings)
    return jax.tree.map(lambda s, sub: put(sub, s), shardings, state,
                        is_leaf=lambda x: isinstance(x, NamedSharding))

  def pipeline(self, cfg: Any, env: Any, eval_env: Any, imit: Any, *,
               build: PipelineBuilder) -> Pipeline:
    """The compiled Pipeline of this layout (keys [S], state, metrics).

    build: the learner (its `pipeline.Learner.build`), make_pipeline(cfg, env, eval_env,
      imit, **kw) -> a one-seed Pipeline; the "envs" layout passes `axis_name=,
      axis_size=` (its state must be a `pipeline.TrainState`). `plan` gave this layout
      only to a learner that takes it.
    """
    if self.mode == "envs":
      return make_env_sharded_pipeline(cfg, env, eval_env, imit, self.mesh, build=build)
    return compile_pipeline(build(cfg, env, eval_env, imit),
                            mesh=self.mesh if self.mode == "seeds" else None)


def compile_pipeline(p: Pipeline, *, mesh: Optional[Mesh] = None) -> Pipeline:
  """jit(vmap(.)) over a leading seed axis; the expert data is shared (not vmapped).

  mesh: a 1-D "seeds" mesh to split the seed axis over its devices (keys, state and
  outputs sharded, expert replicated); None: one device.
  """
  if mesh is not None:
    return jit_seed_sharded(p, mesh)
  return Pipeline(
      init=jax.jit(jax.vmap(p.init, in_axes=(0, None))),
      chunk=jax.jit(jax.vmap(p.chunk, in_axes=(0, None)), donate_argnums=0),
      evaluate=jax.jit(jax.vmap(p.evaluate, in_axes=(0, 0))),
      schedule=p.schedule)


def plan(cfg: Any, *, seeds: int, algorithm: Algorithm,
         devices: Optional[Sequence[jax.Device]] = None, verbose: bool = True) -> Layout:
  """Chooses the layout of a run from its config, its algorithm's row and the devices:
  once, before anything is built (train.validate).

  Args:
    cfg: TrainConfig (uses shard_envs, shard_seeds, num_envs, buffer_size,
      sac.batch_size).
    seeds: S, seeds vmapped together.
    algorithm: cfg.algo's row of the algorithm table (swil_jax/algorithms.py): its
      learner's `shard_seeds` / `shard_envs` say which layouts it takes, its
      `update_batch_size(cfg)` is the imitation update batch that env sharding splits.
    devices: devices to use (default `jax.devices()`, global over hosts).
    verbose: print a note to stderr when seed sharding falls back to one device.

  Returns:
    Layout: "envs" when cfg.shard_envs; "seeds" when cfg.shard_seeds, the learner shards
    seeds, 2+ devices and S % devices == 0; "single" otherwise (one device, the plain
    program).

  Raises:
    config.ConfigError: shard_envs for a learner that does not shard its envs or with
      sizes the device count does not divide, or a multi-process run that would fall back
      to one device.
  """
  devices = list(jax.devices() if devices is None else devices)
  n = len(devices)
  learner = algorithm.learner
  if cfg.shard_envs:
    if not learner.shard_envs:
      raise ConfigError(f"shard_envs: the {learner.name} learner (algo {cfg.algo}) does not "
                        "split its envs over devices; set shard_envs false")
    sizes = {"num_envs": cfg.num_envs, "buffer_size": cfg.buffer_size,
             "sac.batch_size": cfg.sac.batch_size}
    update_batch = algorithm.update_batch_size(cfg)
    if update_batch:
      sizes[f"the imitation update batch ({algorithm.update_batch_formula()})"] = update_batch
    bad = [f"{k} ({v})" for k, v in sizes.items() if v % n]
    if bad:
      raise ConfigError(f"shard_envs over {n} devices needs multiples of {n}: "
                        f"{', '.join(bad)} are not")
    return Layout("envs", make_mesh(ENV_AXIS, devices))
  note = None
  if cfg.shard_seeds and n > 1 and not learner.shard_seeds:
    note = (f"note: the {learner.name} learner (algo {cfg.algo}) runs all seeds on one "
            f"device ({devices[0]}): it does not split its seeds over devices.")
  elif cfg.shard_seeds and n > 1:
    if seeds % n == 0:
      return Layout("seeds", make_mesh(SEED_AXIS, devices))
    note = (f"note: seeds ({seeds}) is not a multiple of the {n} devices; running all seeds "
            f"on one device ({devices[0]}). Use a multiple of {n} seeds to shard them.")
  if jax.process_count() > 1:
    raise ConfigError(f"a {jax.process_count()}-process run must shard: "
                      + (note or "set shard_seeds or shard_envs"))
  if note and verbose:
    print(note, file=sys.stderr)
  return Layout("single", None, note)


# ----------------------------------------------------------------------------- seed layout

def jit_seed_sharded(p: Pipeline, mesh: Mesh) -> Pipeline:
  """jit(vmap(.)) of a one-seed Pipeline with the seed axis split over `mesh`.

  Keys, state and per-seed outputs are sharded on their leading (seed) axis; the
  expert data is replicated; metrics and eval returns come back replicated so that
  every host can read them.
  """
  seeds, rep = NamedSharding(mesh, P(SEED_AXIS)), NamedSharding(mesh, P())
  init = jax.jit(jax.vmap(p.init, in_axes=(0, None)), in_shardings=(seeds, rep),
                 out_shardings=seeds)
  chunk = jax.jit(jax.vmap(p.chunk, in_axes=(0, None)), in_shardings=(seeds, rep),
                  out_shardings=(seeds, rep), donate_argnums=0)
  evaluate = jax.jit(jax.vmap(p.evaluate, in_axes=(0, 0)), in_shardings=(seeds, seeds),
                     out_shardings=rep)
  return Pipeline(init=_placing(init, (seeds, rep)), chunk=chunk,
                  evaluate=_placing(evaluate, (None, seeds)), schedule=p.schedule)


def _placing(fn: Callable, shardings: tuple) -> Callable:
  """Wraps a jitted fn so host arguments are first made global arrays (multi-host); its
  `lower` and `trace` are the jitted fn's."""
  def call(*args):
    args = tuple(a if s is None else put(a, s) for a, s in zip(args, shardings))
    return fn(*args)
  call.lower = lambda *args: fn.lower(*args)
  call.trace = lambda *args: fn.trace(*args)
  return call


# ----------------------------------------------------------------------------- env layout

def env_state_specs() -> Any:
  """PartitionSpec prefix of the global env-sharded TrainState (see module docstring)."""
  split = P(None, ENV_AXIS)
  return TrainState(env_state=split, replay=split, sac=P(), imitation=P(), key=P(),
                    env_steps=P())


def env_state_shardings(mesh: Mesh) -> Any:
  """NamedSharding prefix of the env-sharded TrainState."""
  return jax.tree.map(lambda s: NamedSharding(mesh, s), env_state_specs(),
                      is_leaf=lambda x: isinstance(x, P))


def _to_blocks(state: Any) -> Any:
  """In a shard: the local state -> its block of the global layout (replay gets axis n)."""
  return state.replace(replay=jax.tree.map(lambda x: jnp.expand_dims(x, 1), state.replay))


def _from_blocks(state: Any) -> Any:
  return state.replace(replay=jax.tree.map(lambda x: jnp.squeeze(x, 1), state.replay))


def _shard_map(f: Callable, mesh: Mesh, in_specs: Any, out_specs: Any) -> Callable:
  # check_vma=False: gradients of replicated params stay per-device inside the body
  # (with check_vma=True JAX would already psum them, and the pmean in sac.update
  # would then leave n times the gradient). Replication of the outputs is instead
  # checked by tests/test_sharding.py.
  return jax.shard_map(f, mesh=mesh, in_specs=in_specs, out_specs=out_specs, check_vma=False)


def make_env_sharded_pipeline(cfg: Any, env: Any, eval_env: Any, imit: Any, mesh: Mesh,
                              *, build: PipelineBuilder, axis_name: str = ENV_AXIS
                              ) -> Pipeline:
  """The Pipeline of the env layout: each seed's envs split over `mesh`'s one axis.

  Args:
    cfg: TrainConfig; num_envs, buffer_size, sac.batch_size and the imitation update
      batch must be multiples of the device count n.
    env, eval_env, imit: as for `build`.
    mesh: a 1-D mesh (`make_mesh(ENV_AXIS)`).
    build: the learner (`Layout.pipeline`): one whose `pipeline.Learner.shard_envs`.
    axis_name: the mesh's axis name.

  Returns:
    Pipeline whose init(keys [S], expert) -> state in the global layout,
    chunk(state, expert) -> (state, metrics [S] replicated) and
    evaluate(state, keys [S]) -> returns [S, eval_episodes] (replicated).
  """
  if mesh.axis_names != (axis_name,):
    raise ValueError(f"make_env_sharded_pipeline needs a 1-D mesh with axis {axis_name!r}, "
                     f"got axes {mesh.axis_names}")
  n = mesh.size
  local = build(cfg, env, eval_env, imit, axis_name=axis_name, axis_size=n)
  init_v = jax.vmap(local.init, in_axes=(0, None))
  chunk_v = jax.vmap(local.chunk, in_axes=(0, None))
  specs = env_state_specs()
  shardings = env_state_shardings(mesh)
  rep = NamedSharding(mesh, P())

  init_sm = _shard_map(lambda keys, expert: _to_blocks(init_v(keys, expert)), mesh,
                       in_specs=(P(), P()), out_specs=specs)

  def chunk_body(blocks, expert):
    state, metrics = chunk_v(_from_blocks(blocks), expert)
    return _to_blocks(state), metrics
  chunk_sm = _shard_map(chunk_body, mesh, in_specs=(specs, P()), out_specs=(specs, P()))

  init = jax.jit(init_sm, in_shardings=(rep, rep), out_shardings=shardings)
  chunk = jax.jit(chunk_sm, in_shardings=(shardings, rep), out_shardings=(shardings, rep),
                  donate_argnums=0)
  evaluate = jax.jit(jax.vmap(local.evaluate, in_axes=(0, 0)), in_shardings=(shardings, rep),
                     out_shardings=rep)
  return Pipeline(init=_placing(init, (rep, rep)), chunk=chunk,
                            evaluate=_placing(evaluate, (None, rep)), schedule=local.schedule)

"""The host loop (`train()`); the CLI is swil_jax/cli.py.

The compiled step is the learner's, as cfg.algo's row of the algorithm table
(swil_jax/algorithms.py) names it (swil_jax/learners/offpolicy.py for SAC-based
algorithms, swil_jax/learners/ppo.py and swil_jax/learners/bc.py for their own): a
`pipeline.Pipeline` of init, chunk and evaluate, placed on devices by
swil_jax/sharding.py in the layout `validate` planned from that row. The host loop here
runs one chunk after another and, between chunks, flattens metrics, checks for
divergence, evaluates, logs (swil_jax/runlog.py) and checkpoints; of a learner's state it
reads only `pipeline.LearnerState` (env_steps, the policy to save). `python -m
swil_jax.train` runs `cli.main`. docs/architecture.md has the layers.
"""
import math
import numbers
import os
import sys
import threading
import time
from typing import Any, Callable, NamedTuple, Optional, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from swil_jax import algorithms
from swil_jax import config as config_lib
from swil_jax import demos as demos_lib
from swil_jax import preempt
from swil_jax import presets
from swil_jax import rollout
from swil_jax import runlock
from swil_jax import sharding
from swil_jax import tracecache
from swil_jax import validation
from swil_jax.config import ConfigError, TrainConfig
from swil_jax.pipeline import LearnerState, Pipeline, RunInit, Schedule


def validate(cfg: TrainConfig, *, seeds: int = 1, devices: Optional[Sequence[Any]] = None,
             verbose: bool = False, reward_factors: Optional[Sequence[float]] = None,
             env_reward_factors: Optional[Sequence[float]] = None) -> sharding.Layout:
  """Checks a run without compiling anything; returns its device layout.

  `validation.validate` (every config field), then what cfg.algo's row of the algorithm
  table (swil_jax/algorithms.py) asks: `validation.check_replay` for a learner with a
  replay buffer (`validation.check_no_replay` for one without), `check_reward_factors`
  (arms need a learner that takes them), then
  `sharding.plan`, the device layout, decided here once from the learner's `shard_seeds` /
  `shard_envs` (shard_envs sizes that must split over `devices`, default jax.devices();
  multi-process rules; seed sharding sees all len(reward_factors) * seeds runs). Raises
  ConfigError naming the field. train() calls this once, before anything is built, and
  builds the program in the layout returned. A field left None for the env (num_envs) is
  checked at its env preset's value (`presets.with_env_defaults`).
  verbose: print plan's note when seed sharding falls back to one device.
  """
  cfg = presets.with_env_defaults(cfg)
  validation.validate(cfg, seeds=seeds)
  row = algorithms.algorithm(cfg.algo)
  if row.learner.replay:
    validation.check_replay(cfg, row.update_batch_fields)
  else:
    validation.check_no_replay(cfg, row.learner.name)
  factors = check_reward_factors(cfg, reward_factors)
  check_env_reward_factors(cfg, factors, env_reward_factors)
  runs = seeds * (len(factors) if factors is not None else 1)
  return sharding.plan(cfg, seeds=runs, algorithm=row, devices=devices, verbose=verbose)


def check_reward_factors(cfg: TrainConfig, reward_factors: Optional[Sequence[float]]
                         ) -> Optional[tuple[float, ...]]:
  """train()'s `reward_factors` as a tuple of floats (None stays None); ConfigError if bad.

  They must be a non-empty sequence of finite real numbers, for an algorithm whose learner
  takes per-run arm factors (`pipeline.Learner.arms`, in its row of algorithms.TABLE).
  """
  if reward_factors is None:
    return None
  learner = algorithms.algorithm(cfg.algo).learner
  if not learner.arms:
    raise ConfigError(f"reward_factors (arms) need a learner that takes per-run reward "
                      f"factors: algo must be one of {', '.join(algorithms.arms_algorithms())}"
                      f", got {cfg.algo!r} (the {learner.name} learner)")
  return _real_sequence("reward_factors", reward_factors)


def _real_sequence(name: str, values: Any) -> tuple[float, ...]:
  """`values` as a tuple of floats; ConfigError naming `name` unless it is a non-empty
  sequence of finite real numbers."""
  if isinstance(values, (str, bytes)) or not isinstance(values, Sequence):
    raise ConfigError(f"{name} must be a sequence of numbers, got {values!r}")
  if not values:
    raise ConfigError(f"{name} must hold at least one factor, got an empty sequence")
  for f in values:
    if (isinstance(f, bool) or not isinstance(f, numbers.Real)
        or not math.isfinite(float(f))):
      raise ConfigError(f"{name} must be finite real numbers, got {f!r} in {list(values)!r}")
  return tuple(float(f) for f in values)


def check_env_reward_factors(cfg: TrainConfig, factors: Optional[tuple[float, ...]],
                             env_reward_factors: Optional[Sequence[float]]
                             ) -> Optional[tuple[float, ...]]:
  """train()'s `env_reward_factors` as a tuple of floats (None stays None).

  One per reward factor (so reward_factors must be given), finite reals.
  """
  if env_reward_factors is None:
    return None
  if factors is None:
    raise ConfigError("env_reward_factors needs reward_factors (one env factor per arm)")
  env = _real_sequence("env_reward_factors", env_reward_factors)
  if len(env) != len(factors):
    raise ConfigError(f"env_reward_factors has {len(env)} factors, reward_factors "
                      f"{len(factors)}: give one per arm")
  return env


def device_memory_bytes(device: Any) -> tuple[Optional[int], str]:
  """(bytes a run may use on `device`, what that figure is): the accelerator's
  `memory_stats()["bytes_limit"]`, or for a CPU (no such stats) the host's available
  memory (MemAvailable of /proc/meminfo, else its physical memory); (None, "") when
  neither is known."""
  stats = None
  try:
    stats = device.memory_stats()
  except Exception:   # backends without memory stats raise or return None
    stats = None
  if stats and stats.get("bytes_limit"):
    return int(stats["bytes_limit"]), f"{device.device_kind} memory"
  try:
    with open("/proc/meminfo") as f:
      for line in f:
        if line.startswith("MemAvailable:"):
          return int(line.split()[1]) * 1024, "the host's available memory"
  except OSError:
    pass
  try:
    return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES"), "the host's memory"
  except (ValueError, OSError, AttributeError):
    return None, ""


def _size(n: float) -> str:
  """A byte count for messages: GB, MB or kB (powers of 10)."""
  for unit, scale in (("GB", 1e9), ("MB", 1e6)):
    if n >= scale:
      return f"{n / scale:.2f} {unit}"
  return f"{n / 1e3:.1f} kB"


def check_memory(cfg: TrainConfig, abstract_state: Any, *, runs: int, num_devices: int,
                 device: Any) -> int:
  """Refuses (ConfigError, before anything is compiled) a run whose train state cannot
  fit on one device; returns the state's bytes per device.

  abstract_state: `jax.eval_shape` of the vmapped init (all `runs` runs: replay buffer,
  params, optimizer states, env states), split evenly over `num_devices` devices. Host
  devices (a CPU's, e.g. under --cpu-devices) share the host's memory: there the whole
  state must fit in it.
  """
  from swil_jax.checkpoint import state_bytes
  total = state_bytes(abstract_state)
  need = total // max(1, num_devices)
  have, what = device_memory_bytes(device)
  shared = what.startswith("the host's") and num_devices > 1
  if have is None or (total if shared else need) <= have:
    return need
  replay = getattr(abstract_state, "replay", None)
  detail = ""
  if replay is not None:
    per_run = state_bytes(replay.data) // max(1, runs)
    detail = (f", of which the replay buffers {_size(per_run * runs)} (buffer_size "
              f"{cfg.buffer_size} x {per_run // cfg.buffer_size} bytes per transition x "
              f"{runs} runs)")
  needs = (f"{_size(total)} on the {num_devices} host devices together" if shared
           else f"{_size(need)} per device")
  raise ConfigError(
      f"the train state needs {needs}{detail}, more than the "
      f"{_size(have)} of {what}; lower --buffer_size (or --seeds / the arms)")


# ----------------------------------------------------------------------------- train()

class TrainResult(NamedTuple):
  """Per-run arrays have one row per run: the seeds, or with train(reward_factors=F)
  len(F) * seeds rows, run a * seeds + j being seed j with factor F[a]."""
  state: LearnerState         # final state, leading run (seed) axis
  policy_params: Any          # SAC policy params (+ normalizer) per seed
  metrics: list[dict]         # one entry per log interval (as in metrics.jsonl)
  eval_returns: np.ndarray    # [runs, eval_episodes] of the final evaluation
  normalized_return: Optional[np.ndarray]  # [runs] mean return / expert return
  schedule: Schedule
  # where the wall time went: runlog.TimeBreakdown.summary() (wall_seconds, time_breakdown,
  # seconds_to_first_chunk), as summary.json records it
  time: Optional[dict] = None


class TrainingDiverged(RuntimeError):
  """NaN/inf in losses, params or rewards."""


def seed_keys(seed: int, seeds: int) -> tuple[jax.Array, jax.Array]:
  """Seed i of a sweep is seed `seed + i`: a single run with that seed is identical."""
  base = [jax.random.key(seed + i) for i in range(seeds)]
  return (jnp.stack([jax.random.fold_in(k, 0) for k in base]),
          jnp.stack([jax.random.fold_in(k, 1) for k in base]))


def train(cfg: TrainConfig, *, seeds: int = 1, reward_factors: Optional[Sequence[float]] = None,
          env_reward_factors: Optional[Sequence[float]] = None,
          out_dir: Optional[str] = None,
          resume: bool = False, progress: bool = False, stop_after_chunks: Optional[int] = None,
          wandb: bool = False, devices: Optional[Sequence[Any]] = None,
          cpu_devices: Optional[int] = None, trace_cache: Optional[str] = None,
          compile_ahead: bool = False) -> TrainResult:
  """Trains `seeds` seeds of `cfg` in one vmapped program.

  Args:
    cfg: the run's configuration, run as given, except that a field left None (num_envs)
      first takes the value of the env preset of cfg.env.name (`presets.with_env_defaults`);
      config.json records the filled config. The CLI's config of an env, its env preset's
      other fields included, is `presets.resolve(env=NAME)`.
    seeds: number of seeds vmapped together; seed i of the sweep is seed cfg.seed + i
      (the same as a single run with that seed).
    reward_factors: "arms" in the same program (an algorithm whose learner takes them:
      the off-policy one): F factors on the reward (e.g. (1.0, 0.0, -1.0): as configured,
      zeroed, sign-flipped). The program then vmaps len(F) * seeds runs; run a * seeds + j
      is seed j (its PRNG keys, train and eval, are those of seed j without factors) with
      F[a] x the reward (rewards/shaping.py; the run of `config.with_reward_factor(cfg,
      F[a])`). Every per-seed array (metrics' `*_per_seed`, eval returns, policy params,
      the state) has that many rows in that order.
      Recorded in config.json (`reward_factors`; `seeds` stays S) and summary.json.
    env_reward_factors: with reward_factors, one weight per arm of the env's own reward
      added to that arm's reward (default 0 for every arm). Arm (0, 1) is SAC on the env
      reward with the same seeds and SAC settings (its projection net still trains, and
      is not used): the reference of what the budget allows, in the same program.
      Recorded as `env_reward_factors` in config.json and summary.json.
    out_dir: run directory (config.json, metrics.jsonl, tb/, checkpoints/, policy/,
      summary.json). Refuses an existing non-empty directory unless `resume`.
    resume: continue from the newest readable checkpoint in out_dir.
    progress: print a progress line (env steps/s, latest eval return) to stderr.
    stop_after_chunks: stop (as if killed) after this many chunks; for tests.
    devices: the devices to spread over (default jax.devices(), all hosts); the
      layout follows cfg.shard_seeds / cfg.shard_envs (swil_jax/sharding.py).
    cpu_devices: the host-device count this process's CPU was split into before jax
      started (`cpu_devices.use`, the CLI's --cpu-devices; another count rounds floats
      otherwise), or None (not split). Recorded in config.json; a resume must give the
      stored value (ConfigError); on a CPU the process must have that many devices.
    trace_cache: a directory for the run's traced programs (swil_jax/tracecache.py): a
      later run of the same configuration reads them instead of tracing and lowering its
      Python again (the CLI's: `<compile cache>/swil_jax-traces`). None: trace them.
      Used on one device; summary.json's `trace_cache` says what it did.
    compile_ahead: compile the chunk and evaluation programs on a background thread while
      init compiles and runs (`_CompileAhead`; one device of one process, else ignored).
      The same programs and numbers; summary.json's `compile_ahead` gives each compile's
      seconds. Off by default: on a 2-core CPU the concurrent compiles share the cores
      and the first chunk came later (experiments/results/README.md).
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
    return _train_impl(cfg, seeds=seeds, reward_factors=reward_factors,
                       env_reward_factors=env_reward_factors, out_dir=out_dir,
                       resume=resume, progress=progress,
                       stop_after_chunks=stop_after_chunks, wandb=wandb, devices=devices,
                       cpu_devices=cpu_devices, trace_cache=trace_cache,
                       compile_ahead=compile_ahead, stop=stop, lock=lock)


def _train_impl(cfg: TrainConfig, *, seeds: int, reward_factors: Optional[Sequence[float]],
                env_reward_factors: Optional[Sequence[float]],
                out_dir: Optional[str], resume: bool,
                progress: bool, stop_after_chunks: Optional[int], wandb: bool,
                devices: Optional[Sequence[Any]], cpu_devices: Optional[int],
                trace_cache: Optional[str], compile_ahead: bool,
                stop: preempt.StopOnSignal, lock: runlock.RunLock) -> TrainResult:
  """train()'s steps, in order: every check that needs no build (config, factors, run
  directory, demos: `_claim_run_dir`), the program (`_build`), the memory check, the state
  (`_restore_or_init`), the compiled chunk and evaluation, the chunks (`_run_chunks`), the
  result; the wall time of each step goes into a `runlog.TimeBreakdown` (summary.json,
  `TrainResult.time`)."""
  from swil_jax import runlog   # orbax: imported when a run starts, not for --help
  timing = runlog.TimeBreakdown()
  cfg = presets.with_env_defaults(cfg)   # the same config as the CLI's for the same fields
  check_cpu_devices(cpu_devices)
  layout = validate(cfg, seeds=seeds, devices=devices, verbose=True,   # device layout
                    reward_factors=reward_factors, env_reward_factors=env_reward_factors)
  factors = check_reward_factors(cfg, reward_factors)
  env_factors = check_env_reward_factors(cfg, factors, env_reward_factors)
  runs = seeds * (len(factors) if factors is not None else 1)
  if out_dir:
    _claim_run_dir(out_dir, cfg, seeds=seeds, factors=factors, env_factors=env_factors,
                   cpu_devices=cpu_devices, resume=resume, lock=lock)
  prog = _build(cfg, layout, seeds=seeds, factors=factors, env_factors=env_factors,
                trace_cache=trace_cache, timing=timing)
  # The init program traced once (or read from the trace cache), not compiled: its abstract
  # output state is the memory check's and the restore's template, and the same program is
  # compiled for a fresh start.
  abstract = prog.init.out_info(prog.init_arg, prog.experts)
  check_memory(cfg, abstract, runs=runs, num_devices=prog.layout.num_devices,
               device=jax.devices()[0])
  run = (runlog.RunDir(out_dir, cfg=cfg, seeds=seeds, resume=resume, wandb=wandb, checked=True,
                       reward_factors=factors, env_reward_factors=env_factors,
                       cpu_devices=cpu_devices)
         if out_dir else None)
  timing.add("setup", time.perf_counter() - timing.start)
  ahead = _compile_ahead(prog, abstract, timing) if compile_ahead else None
  state, start_chunk, lines = _restore_or_init(prog, run, abstract, resume=resume,
                                               timing=timing)
  if run is not None:   # for the disk-full messages
    run.state_bytes = runlog.state_bytes(state)
  with timing.part("compile_chunk"):
    _compiled(ahead, prog.chunk, state, prog.experts)
  # (without `ahead`, _run_chunks compiles the evaluation program while the first chunk runs)

  state, returns, done = _run_chunks(prog, state, lines, run, runs=runs,
                                     start_chunk=start_chunk, stop=stop,
                                     stop_after_chunks=stop_after_chunks, progress=progress,
                                     arms=(factors, env_factors, seeds), timing=timing,
                                     ahead=ahead)
  sched = prog.pipe.schedule
  if stop.requested and done < sched.num_chunks:
    _stop_at_boundary(stop, run, state, done, sched)   # raises TrainingStopped
  if returns is None and start_chunk >= sched.num_chunks:
    # Resumed a finished run (e.g. killed while saving the policy): redo its final eval.
    with timing.part("compile_evaluate"):
      _compiled(ahead, prog.evaluate, state, _eval_keys(prog, 0))
    with timing.part("evaluations"):
      returns = _evaluate(prog, state, sched.num_chunks)

  policy_params = sharding.host_view(state.policy_tree())
  expert = prog.expert
  norm = (returns.mean(axis=1) / expert.return_mean
          if returns is not None and expert.return_mean else None)
  result = TrainResult(state=state, policy_params=policy_params, metrics=lines,
                       eval_returns=returns, normalized_return=norm, schedule=sched)
  if run is not None and (stop_after_chunks is None or stop_after_chunks >= sched.num_chunks):
    run.finish(result, timing=timing, expert=expert, obs_size=prog.obs_size,
               action_size=prog.action_size)
  elif run is not None:
    with timing.part("checkpoints"):
      run.checkpointer.wait()
  return result._replace(time=timing.summary())


def check_cpu_devices(cpu_devices: Optional[int]) -> None:
  """ConfigError unless a given `cpu_devices` is what a CPU process has (its host devices,
  split before jax started): config.json records only a count the run had."""
  if cpu_devices is None:
    return
  if isinstance(cpu_devices, bool) or not isinstance(cpu_devices, int) or cpu_devices < 1:
    raise ConfigError(f"cpu_devices must be a positive integer, got {cpu_devices!r}")
  if jax.default_backend() == "cpu" and jax.device_count() != cpu_devices:
    raise ConfigError(f"cpu_devices={cpu_devices}, but this process has {jax.device_count()} "
                      "CPU device(s): split the cores before jax starts "
                      "(swil_jax/cpu_devices.py: use)")


def _claim_run_dir(out_dir: str, cfg: TrainConfig, *, seeds: int,
                   factors: Optional[tuple[float, ...]],
                   env_factors: Optional[tuple[float, ...]], cpu_devices: Optional[int],
                   resume: bool, lock: runlock.RunLock) -> None:
  """Checks `out_dir` (read-only: a refused trainer leaves an existing directory as it
  was; another live trainer on it: RunDirLocked), then locks it for this process, then
  checks it again now that no other trainer can write it."""
  from swil_jax import runlog
  if jax.process_count() > 1:   # multi-host (swil_jax/sharding.py, docs/multihost.md)
    raise ConfigError(f"a run directory (--out) in a {jax.process_count()}-process run is not "
                      "supported yet: every process would write it; run without --out")
  runlock.check_unlocked(out_dir)   # a live trainer on it: RunDirLocked
  runlog.check_run_dir(out_dir, resume=resume, cfg=cfg, seeds=seeds, reward_factors=factors,
                       env_reward_factors=env_factors, cpu_devices=cpu_devices)
  lock.acquire(out_dir, resume=resume)
  runlog.check_run_dir(out_dir, resume=resume)


class _Program(NamedTuple):
  """What `_build` makes: the run's pipeline on its devices, its programs and its inputs."""
  layout: sharding.Layout
  pipe: Pipeline
  init: tracecache.Program       # pipe's init, chunk and evaluate, each traced (or read
  chunk: tracecache.Program      # from the trace cache) and compiled once
  evaluate: tracecache.Program
  expert: demos_lib.ExpertData
  experts: Any        # expert.transitions, placed by the layout
  init_arg: Any       # pipe.init's first argument: train keys [R], or a RunInit of arms
  eval_keys: jax.Array   # [R] evaluation keys (runs R = arms x seeds)
  obs_size: int
  action_size: int


def _build(cfg: TrainConfig, layout: sharding.Layout, *, seeds: int,
           factors: Optional[tuple[float, ...]],
           env_factors: Optional[tuple[float, ...]], trace_cache: Optional[str] = None,
           timing: Any = None) -> _Program:
  """Reads the demos (their errors come before the env build, ~30 s for MJX on CPU), builds
  the env, the reward and the learner's pipeline (cfg.algo's row of algorithms.TABLE, in
  the layout `validate` planned from it), its programs (`_programs`: from `trace_cache`
  where it serves) and the per-run keys (run a * seeds + j: seed j's keys with arm a's
  factors)."""
  demo_file = demos_lib.read_demos(cfg)
  env = rollout.make_env(cfg.env)
  obs_size, action_size = rollout.obs_size(env), rollout.action_size(env)
  expert = demos_lib.load_expert(cfg, obs_size, action_size, demos=demo_file)
  imit = algorithms.make_reward(cfg.algo, cfg, obs_size, action_size)
  pipe = layout.pipeline(cfg, env, env, imit, build=algorithms.algorithm(cfg.algo).learner.build)
  train_keys, eval_keys = seed_keys(cfg.seed, seeds)
  init_arg: Any = train_keys
  if factors is not None:
    train_keys, eval_keys = (jnp.concatenate([k] * len(factors)) for k in (train_keys, eval_keys))
    init_arg = RunInit(train_keys, jnp.repeat(jnp.asarray(factors), seeds),
                       jnp.repeat(jnp.asarray(env_factors or (0.0,) * len(factors)), seeds))
  init, chunk, evaluate = _programs(cfg, layout, pipe, seeds=seeds, factors=factors,
                                    env_factors=env_factors, directory=trace_cache,
                                    timing=timing)
  return _Program(layout, pipe, init, chunk, evaluate, expert,
                  layout.replicate(expert.transitions), init_arg, eval_keys, obs_size,
                  action_size)


def _programs(cfg: TrainConfig, layout: sharding.Layout, pipe: Pipeline, *, seeds: int,
              factors: Optional[tuple[float, ...]], env_factors: Optional[tuple[float, ...]],
              directory: Optional[str], timing: Any) -> tuple[tracecache.Program, ...]:
  """pipe's init, chunk (its state donated) and evaluate as `tracecache.Program`s: kept in
  `directory` under the run's key on a one-device layout of one process, else plain jit.
  `timing.notes["trace_cache"]` (summary.json) records which, and why not."""
  store, note = None, None
  if directory is not None:
    why = (tracecache.can_export() or
           (f"the {layout.mode!r} device layout's shardings are not kept"
            if layout.mode != "single" or jax.process_count() > 1 else None))
    if why is None:
      import dataclasses
      import json
      key = tracecache.run_key(json.dumps(dataclasses.asdict(cfg), sort_keys=True),
                               seeds=seeds, factors=factors, env_factors=env_factors)
      store = tracecache.Store(directory, key)
      note = {"directory": os.path.join(directory, key)}
    else:
      note = {"off": why}
  programs = (tracecache.Program(pipe.init, "init", store),
              tracecache.Program(pipe.chunk, "chunk", store, donate_first=True),
              tracecache.Program(pipe.evaluate, "evaluate", store))
  if timing is not None and note is not None:
    def state() -> dict:   # read when the summary is made: "read" from the cache, "traced"
      return {**note, "programs": {
          p.name: (f"plain jit: {p.not_exported}" if p.not_exported else
                   {True: "read", False: "traced"}.get(p.hit)) for p in programs}
              } if store is not None else note
    timing.notes["trace_cache"] = state
  return programs


class _CompileAhead:
  """Programs lowered on the calling thread, then compiled one after another on a
  background thread while the caller restores, or compiles and runs init. XLA compiles
  without holding the GIL, so where the compiles do not compete for the same cores the
  run's start costs about the longer of init's compile and the chunk's rather than their
  sum, and the evaluation's compile stays off the path to the first chunk; on a 2-core
  CPU they do compete (XLA's CPU compile already uses both), and the first chunk came
  later (train(compile_ahead=)). Lowering (tracing) stays on the caller's thread, whose
  JAX config it reads; a program is compiled for ShapeDtypeStructs of its arguments
  (init's abstract output state), which on a one-device layout is the program the call
  with the arrays uses.

  `wait(name)` blocks until that program is compiled (raising its compile's error there, or
  that of a program before it, after which none is compiled);
  `seconds[name]`: each compile's own duration (summary.json's `compile_ahead`), beside the
  time_breakdown's compile_<name>, which holds the caller's lowering and its wait only.
  """

  def __init__(self, programs: Sequence[tuple[tracecache.Program, tuple]], timing: Any):
    self.seconds: dict[str, float] = {}
    self._done = {p.name: threading.Event() for p, _ in programs}
    self._errors: dict[str, BaseException] = {}
    lowered = []
    for p, args in programs:
      with timing.part(f"compile_{p.name}"):
        lowered.append((p, p.lower(*args)))
    # A daemon: a run that fails before it needs a program does not wait for its compile.
    threading.Thread(target=self._compile, args=(lowered,), name="swil_jax-compile",
                     daemon=True).start()

  def _compile(self, lowered: list) -> None:
    for i, (p, lo) in enumerate(lowered):
      t = time.perf_counter()
      try:
        p.compile_lowered(lo)
      except BaseException as e:  # noqa: BLE001 -- raised on the caller's thread by wait()
        # train() raises it at its next wait: the programs after it are not compiled
        for q, _ in lowered[i:]:
          self._errors[q.name] = e
          self._done[q.name].set()
        return
      finally:
        self.seconds[p.name] = time.perf_counter() - t
      self._done[p.name].set()

  def wait(self, name: str) -> None:
    self._done[name].wait()
    if name in self._errors:
      raise self._errors[name]


def _compile_ahead(prog: _Program, abstract: Any, timing: Any) -> Optional[_CompileAhead]:
  """train(compile_ahead=True): the chunk and evaluation programs compiling in the
  background (`_CompileAhead`) on a one-device layout of one process; None on the others,
  whose programs are compiled for the placed state's shardings (train() then compiles them
  in turn). `timing.notes["compile_ahead"]` (summary.json): each background compile's
  seconds."""
  if prog.layout.mode != "single" or jax.process_count() > 1:
    return None
  ahead = _CompileAhead([(prog.chunk, (abstract, prog.experts)),
                         (prog.evaluate, (abstract, _eval_keys(prog, 0)))], timing)
  timing.notes["compile_ahead"] = lambda: {k: round(v, 3) for k, v in ahead.seconds.items()}
  return ahead


def _compiled(ahead: Optional[_CompileAhead], program: tracecache.Program, *args) -> None:
  """`program` compiled: waited for where `ahead` compiles it, else compiled here for
  arguments like `args`."""
  if ahead is not None:
    ahead.wait(program.name)
  else:
    program.compile(*args)


def _restore_or_init(prog: _Program, run: Any, abstract: Any, *, resume: bool,
                     timing: Any) -> tuple[LearnerState, int, list[dict]]:
  """(state, chunks already done, their metrics lines): the newest readable checkpoint of
  a resumed run (restoring runs no init program; killed before the first checkpoint: start
  over; `abstract`, init's output ShapeDtypeStructs, is the restore's template), else
  `prog.init`, compiled ahead of the call so that `timing` (a runlog.TimeBreakdown) holds
  compile_init and init apart."""
  state, start_chunk, lines = None, 0, []
  if run is not None and resume:
    with timing.part("restore"):
      restored = run.checkpointer.restore_latest(abstract)
    if restored is None:
      lines = run.truncate_metrics(0)
    else:
      _, state, meta = restored
      state = prog.layout.place_state(state)
      start_chunk = int(meta["chunk"])
      lines = run.truncate_metrics(int(meta["env_steps"]))
      if [m.get("chunk") for m in lines] != list(range(1, start_chunk + 1)):
        import warnings
        warnings.warn(f"{run.metrics_path} holds chunks {[m.get('chunk') for m in lines]} "
                      f"but the checkpoint is at chunk {start_chunk}: its curve has gaps")
    run.log_event({"resumed": True, "resumed_from_chunk": start_chunk,
                   "env_steps": int(meta["env_steps"]) if restored else 0})
  if state is None:
    with timing.part("compile_init"):   # the call below reuses this program
      prog.init.compile(prog.init_arg, prog.experts)
    with timing.part("init"):
      state = prog.init(prog.init_arg, prog.experts)
      jax.block_until_ready(state)
  else:
    with timing.part("restore"):
      jax.block_until_ready(state)
  return state, start_chunk, lines


def _eval_keys(prog: _Program, chunk: int) -> jax.Array:
  """The evaluation keys after `chunk` chunks: each run's eval key folded with `chunk`, so
  an evaluation does not depend on how many this process ran (a resume)."""
  return jax.vmap(jax.random.fold_in, in_axes=(0, None))(prog.eval_keys, chunk)


def _evaluate(prog: _Program, state: LearnerState, chunk: int) -> np.ndarray:
  """Eval returns [R, episodes] after `chunk` chunks, waited for."""
  return np.asarray(jax.device_get(prog.evaluate(state, _eval_keys(prog, chunk))))


def _nonfinite(m: dict, returns: Optional[np.ndarray], runs: int) -> tuple[list[str], set[int]]:
  """(the non-finite quantities, the run indices that have them) of a chunk's metrics and
  eval returns; `nonfinite_params` counts the params that are."""
  bad, bad_runs = [], set()
  for k, v in m.items():
    v = np.asarray(v).reshape(runs, -1)
    flags = (v > 0) if k == "nonfinite_params" else ~np.isfinite(v)
    if np.any(flags):
      bad.append("params" if k == "nonfinite_params" else k)
      bad_runs.update(np.nonzero(flags.any(axis=1))[0].tolist())
  if returns is not None and not np.all(np.isfinite(returns)):
    bad.append("eval_return")
    bad_runs.update(np.nonzero(~np.isfinite(returns).all(axis=1))[0].tolist())
  return bad, bad_runs


def eval_shown(line: dict, factors: Optional[Sequence[float]],
               env_factors: Optional[Sequence[float]], seeds: int
               ) -> float | dict[str, float]:
  """The eval return the progress bar shows for a metrics line with an evaluation: the mean
  over the seeds, or with arms {arm name: the mean over that arm's seeds} (a control's
  return is not SWIL's: their mean would show neither)."""
  if factors is None:
    return line["eval_return_mean"]
  return config_lib.arm_means(line["eval_return_per_seed"], factors, env_factors, seeds)


class _InFlight(NamedTuple):
  """A chunk dispatched and not yet logged: what `_log_chunk` reads of it."""
  chunk: int              # its number, 1-based: the state's chunk boundary after it
  metrics: Any            # its metrics, on the device
  env_steps: Any          # a device copy of state.env_steps (the next chunk takes the state)
  returns: Any            # the evaluation dispatched after it (device), or None
  dispatched: float       # perf_counter() at its dispatch
  eval_dispatched: Optional[float]


def _dispatch(prog: _Program, state: LearnerState, chunk: int, *,
              evaluate: bool, timing: Any,
              after_chunk: Callable[[LearnerState, bool], None]
              ) -> tuple[LearnerState, _InFlight]:
  """Dispatches chunk `chunk` + 1 on `state` and, when `evaluate`, the evaluation of the
  state it makes; waits for neither (JAX's asynchronous dispatch). `after_chunk(state,
  evaluate)` runs on the host between the two, while the chunk runs. The chunk donates its input
  state: what the host reads of it later is in the returned _InFlight."""
  timing.first_chunk()
  t = time.perf_counter()
  state, m = prog.chunk(state, prog.experts)
  steps = jnp.copy(state.env_steps)
  after_chunk(state, evaluate)
  returns, t_eval = None, None
  if evaluate:
    t_eval = time.perf_counter()
    returns = prog.evaluate(state, _eval_keys(prog, chunk + 1))
  return state, _InFlight(chunk + 1, m, steps, returns, t, t_eval)


def _log_chunk(prog: _Program, f: _InFlight, lines: list[dict], run: Any, *, runs: int,
               timing: Any) -> tuple[dict, Optional[np.ndarray]]:
  """Waits for chunk `f` (and its evaluation), checks it for divergence (TrainingDiverged,
  nothing logged for it) and returns (its metrics line, its eval returns or None); the
  line's chunk_seconds / eval_seconds are the device's time for them (`timing`)."""
  sched, expert = prog.pipe.schedule, prog.expert
  jax.block_until_ready(f.metrics)
  elapsed = timing.device_interval("chunks", f.dispatched, time.perf_counter())
  eval_seconds = None
  if f.returns is not None:
    jax.block_until_ready(f.returns)
    eval_seconds = timing.device_interval("evaluations", f.eval_dispatched, time.perf_counter())
  with timing.part("logging"):
    m, returns = jax.device_get((f.metrics, f.returns))
    env_steps = int(np.asarray(sharding.to_host(f.env_steps)).reshape(-1)[0])
    line = {"chunk": f.chunk, "env_steps": env_steps,
            "steps_per_sec": sched.chunk_env_steps * runs / max(elapsed, 1e-9),
            "chunk_seconds": elapsed}
    for k, v in m.items():
      v = np.asarray(v, np.float64)
      line[k] = float(np.mean(v))
      line[k + "_per_seed"] = v.tolist()
    if returns is not None:
      returns = np.asarray(returns)
      line["eval_return_mean"] = float(returns.mean())
      line["eval_return_per_seed"] = returns.mean(axis=1).tolist()
      line["eval_return_std_per_seed"] = returns.std(axis=1).tolist()
      if expert.return_mean:
        norm = returns.mean(axis=1) / expert.return_mean
        line["normalized_return_per_seed"] = norm.tolist()
        line["normalized_return_mean"] = float(norm.mean())
      line["eval_seconds"] = eval_seconds
    bad, bad_runs = _nonfinite(m, returns, runs)
  if bad:
    kept = run.checkpointer.steps() if run is not None else []   # after a save in flight
    msg = (f"training diverged at env step {env_steps} (chunk {f.chunk}, env steps "
           f"{env_steps - sched.chunk_env_steps}-{env_steps}): non-finite {', '.join(bad)} "
           f"in seed index {', '.join(map(str, sorted(bad_runs)))}; nothing was logged or "
           "checkpointed for this chunk; last good checkpoint: "
           + (f"chunk {kept[-1]} ({run.checkpointer.directory}/{kept[-1]})" if kept else
              "none" if run is not None else "none (no run directory)"))
    if run is not None:
      run.log_event({"diverged": msg, "env_steps": env_steps})
    raise TrainingDiverged(msg)
  return line, returns


def _saves(sched: Schedule, run: Any, chunk: int) -> bool:
  """Whether chunk boundary `chunk` is checkpointed (every checkpoint_every_chunks and the
  last, with a run directory and checkpoint_every > 0)."""
  every = sched.checkpoint_every_chunks
  return run is not None and bool(every) and (chunk % every == 0 or chunk == sched.num_chunks)


def _run_chunks(prog: _Program, state: LearnerState, lines: list[dict], run: Any,
                *, runs: int, start_chunk: int, stop: preempt.StopOnSignal,
                stop_after_chunks: Optional[int], progress: bool,
                arms: tuple[Optional[tuple[float, ...]], Optional[tuple[float, ...]], int],
                timing: Any, ahead: Optional[_CompileAhead] = None
                ) -> tuple[LearnerState, Optional[np.ndarray], int]:
  """The host loop: one compiled chunk after another until the schedule's end, a stop
  signal or `stop_after_chunks`, one chunk ahead of the host.

  Chunk c + 1 (and the evaluation after it, every eval_every_chunks and at the end) is
  dispatched before the host waits for chunk c, so the device goes from one to the next
  while the host logs c (`_log_chunk`: its metrics line, means and `_per_seed` lists, the
  divergence check), appends the line to `lines` and metrics.jsonl, and updates the
  progress bar (`eval_shown`; arms: the run's (reward factors, env reward factors,
  seeds)): one wait per chunk. A bad chunk c is found while c + 1 runs; nothing is logged
  or checkpointed for either, as the synchronous loop does for c alone. A chunk whose
  boundary is checkpointed is logged before the next is dispatched, since that one takes
  (donates) the state: the state is copied on the device (`checkpoint.Checkpointer.stage`;
  to host memory at once where the device lacks room for a second copy), its line is
  written, and the copy goes to host memory and disk in the background while the next
  chunks run. A stop signal ends the loop at the boundary of the last chunk dispatched. The
  evaluation keys and programs are those of a loop that waits for each chunk, so the
  metrics lines are the same numbers. Returns (state, last eval returns or None, chunks
  done); on an error the save in flight is waited for (its own error dropped). The
  evaluation program comes from `ahead` where it compiles there.
  """
  from swil_jax import runlog
  sched = prog.pipe.schedule
  bar = runlog.Progress(sched.total_env_steps, enabled=progress)
  state_box = [state]
  last = {"returns": None, "shown": None, "done": start_chunk}

  def log(f: _InFlight) -> None:
    line, returns = _log_chunk(prog, f, lines, run, runs=runs, timing=timing)
    if returns is not None:
      last["returns"] = returns
      last["shown"] = eval_shown(line, *arms)
    saves = _saves(sched, run, f.chunk)
    snapshot = None
    if saves:   # nothing else is in flight: state_box holds this chunk's state
      t = time.perf_counter()
      with timing.part("checkpoints"):
        snapshot = run.checkpointer.stage(state_box[0], {"chunk": f.chunk,
                                                         "env_steps": line["env_steps"]})
      line["checkpoint_seconds"] = time.perf_counter() - t
    with timing.part("logging"):
      if run is not None:
        run.checkpointer.raise_if_failed()   # a background save that failed stops the run
      so_far = timing.summary()   # the breakdown to here: a run killed later keeps it
      line["wall_seconds"] = so_far["wall_seconds"]
      line.update(runlog.breakdown_keys(so_far["time_breakdown"]))
      line["seconds_to_first_chunk"] = so_far["seconds_to_first_chunk"]
      lines.append(line)
      if run is not None:
        run.append_metrics(line)
      bar.update(line["env_steps"], line["steps_per_sec"], last["shown"])
    if saves:
      with timing.part("checkpoints"):
        run.checkpointer.write_async(f.chunk, snapshot)
    last["done"] = f.chunk

  def more(dispatched: int) -> bool:
    return (dispatched < sched.num_chunks and not stop.requested
            and (stop_after_chunks is None or dispatched < stop_after_chunks))

  eval_compiled = False

  def compile_evaluate(s: LearnerState, evaluating: bool) -> None:
    """Compiles the evaluation program once, after the first chunk's dispatch: its compile
    overlaps that chunk instead of delaying it (later calls of prog.evaluate reuse it).
    With `ahead`, waits for its compile there before the first evaluation only: the
    chunks before it run while it compiles."""
    nonlocal eval_compiled
    if not eval_compiled and (ahead is None or evaluating):
      with timing.part("compile_evaluate"):
        _compiled(ahead, prog.evaluate, s, _eval_keys(prog, 0))
      eval_compiled = True

  flight: Optional[_InFlight] = None
  dispatched = start_chunk
  try:
    while True:
      if flight is not None and (not more(dispatched) or _saves(sched, run, flight.chunk)):
        log(flight)
        flight = None
      if not more(dispatched):
        break
      evaluate = ((dispatched + 1) % sched.eval_every_chunks == 0
                  or dispatched + 1 == sched.num_chunks)
      state_box[0], new = _dispatch(prog, state_box[0], dispatched,
                                    evaluate=evaluate, timing=timing,
                                    after_chunk=compile_evaluate)
      dispatched += 1
      if flight is not None:
        log(flight)   # while the chunk just dispatched runs
      flight = new
  except BaseException:
    if run is not None:
      try:
        run.checkpointer.wait()
      except Exception:  # noqa: BLE001 -- the error being raised is the one to report
        pass
    raise
  bar.close()
  return state_box[0], last["returns"], last["done"]


def _stop_at_boundary(stop: preempt.StopOnSignal, run: Any, state: LearnerState, done: int,
                      sched: Schedule) -> None:
  """Checkpoints chunk boundary `done` (if not saved yet), logs it, raises TrainingStopped.

  Its metrics line is already written. With checkpoint_every=0 nothing is saved and the
  message says that `--resume` starts over.
  """
  from swil_jax import runlog
  env_steps = int(np.asarray(sharding.to_host(state.env_steps)).reshape(-1)[0])
  where = f"stopped by {stop.name} at chunk {done}/{sched.num_chunks} (env step {env_steps})"
  saved = run is not None and sched.checkpoint_every_chunks > 0
  if run is None:
    msg = f"{where}; nothing was saved (no run directory)"
  elif not saved:
    msg = (f"{where}; checkpoint_every=0 keeps no checkpoints, so this progress is lost: "
           f"`{runlog.resume_command(run.path)}` starts over")
  else:
    if done and done not in run.checkpointer.steps():
      run.checkpointer.save(done, state, {"chunk": done, "env_steps": env_steps})
    what = (f"checkpoint {run.checkpointer.directory}/{done}" if done else
            "no chunk had finished, nothing to save")
    msg = f"{where}: {what}; resume with: {runlog.resume_command(run.path)}"
  if run is not None:
    run.log_event({"stopped": stop.name, "chunk": done, "env_steps": env_steps,
                   "checkpoint": done if saved and done else None})
  raise preempt.TrainingStopped(msg, signum=stop.signum, chunk=done, progress_saved=saved)


if __name__ == "__main__":
  # The CLI is swil_jax/cli.py (it imports this module as swil_jax.train: under `python -m`
  # this file is also `__main__`, whose classes would be other classes than the ones
  # swil_jax.train raises).
  from swil_jax import cli
  sys.exit(cli.main())

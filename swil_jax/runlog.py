"""The run directory: config.json, metrics.jsonl, TensorBoard, checkpoints, policy, summary.

Layout of `--out DIR`:
  config.json     the full TrainConfig, seeds, reward_factors (train(reward_factors=...):
                  then len(factors) * seeds runs, run a * seeds + j = seed j, factor a;
                  absent otherwise), versions, command line
  metrics.jsonl   one JSON line per log interval (appended; rewritten on resume so
                  that it ends exactly at the restored checkpoint); each line holds the
                  wall time's breakdown so far (`time_<part>` seconds per part,
                  `seconds_to_first_chunk`, `wall_seconds`), so a run killed before
                  summary.json keeps it
  events.jsonl    notable events (divergence, resume)
  tb/             TensorBoard event files (scalars: per-seed means)
  checkpoints/    orbax checkpoints of the full train state (last k kept)
  policy/         orbax checkpoint of the SAC policy params + obs normalizer (all seeds)
  policy.json     what `swil_jax.policy.load_policy` needs to rebuild the policy
  summary.json    final eval returns, normalized returns, and where the wall time went:
                  `wall_seconds`, `time_breakdown` (seconds per part, `TIME_PARTS` plus
                  "other"), `seconds_to_first_chunk` (`TimeBreakdown`)

Every write either completes or leaves the file as it was: whole-file writes go through a
temporary file and a rename, appends are cut back to their old size when they fail. A full
disk (ENOSPC / EDQUOT) raises `checkpoint.DiskFull` naming the file, the bytes it needed,
the free space and the size of one checkpoint of the run (docs/cluster.md).
"""
import contextlib
import dataclasses
import json
import os
import platform
import shlex
import sys
import time
from pathlib import Path
from typing import Any, Callable, Iterator, Mapping, Optional, Sequence

import jax

from swil_jax import fileio
from swil_jax.checkpoint import DiskFull, free_bytes, is_disk_full, mb, state_bytes
from swil_jax.config import ConfigError, config_from_dict, split_arms
from swil_jax.runlock import LOCK_FILE


# The packages whose versions a run's config.json records.
RUN_PACKAGES = ("jax", "jaxlib", "flax", "optax", "brax", "mujoco", "mujoco-mjx",
                "orbax-checkpoint", "numpy")


def package_versions(packages: Sequence[str], *, missing: Optional[str] = None
                     ) -> dict[str, Optional[str]]:
  """{"python": its version, then each package: its installed version, or `missing`}.

  The provenance record of run directories and of the experiments' result files.
  """
  import importlib.metadata as md
  out = {"python": platform.python_version()}
  for name in packages:
    try:
      out[name] = md.version(name)
    except md.PackageNotFoundError:
      out[name] = missing
  return out


def resume_command(out_dir: Any) -> str:
  """The shell command that continues the run in `out_dir`."""
  return f"python -m swil_jax.train --out {shlex.quote(str(out_dir))} --resume"


def _append(path: Path, text: str | bytes) -> None:
  """Appends `text` durably (fsync); on failure the file is cut back to its old size."""
  data = text.encode() if isinstance(text, str) else text
  fd = os.open(path, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)
  try:
    size = os.fstat(fd).st_size
    try:
      view = memoryview(data)
      while view:
        view = view[os.write(fd, view):]
      os.fsync(fd)
    except BaseException:
      with contextlib.suppress(OSError):
        os.ftruncate(fd, size)
      raise
  finally:
    os.close(fd)


class _TensorBoard:
  """TensorBoard scalars: one event file, appended synchronously, one line at a time.

  tensorboardX's SummaryWriter writes from a thread; on a full disk that thread dies and
  its bounded queue then blocks the training loop forever (seen on a 200 kB tmpfs). This
  writes the same TFRecord event files (tensorboardX's protos and CRC) with `_append`, so
  a line's events are written whole or not at all, in the caller's thread.
  """

  def __init__(self, logdir: Path, purge_step: Optional[int]):
    import socket

    from tensorboardX.proto import event_pb2
    self._pb = event_pb2
    logdir.mkdir(parents=True, exist_ok=True)
    # tensorboardX's file name: events.out.tfevents.<unix seconds>.<host>
    self.path = logdir / f"events.out.tfevents.{str(time.time())[:10]}.{socket.gethostname()}"
    first = [event_pb2.Event(wall_time=time.time(), file_version="brain.Event:2")]
    if purge_step is not None:   # TensorBoard hides older files' events from this step on
      first.append(event_pb2.Event(wall_time=time.time(), step=purge_step,
                                   session_log=event_pb2.SessionLog(
                                       status=event_pb2.SessionLog.START)))
    self._write(first)

  def _write(self, events: list) -> None:
    import struct

    from tensorboardX.record_writer import masked_crc32c
    out = bytearray()
    for e in events:   # TFRecord: length, its masked CRC-32C, data, its masked CRC-32C
      data = e.SerializeToString()
      header = struct.pack("<Q", len(data))
      out += header + struct.pack("<I", masked_crc32c(header)) + data
      out += struct.pack("<I", masked_crc32c(data))
    _append(self.path, bytes(out))

  def add_scalars(self, scalars: dict[str, float], step: int) -> None:
    from tensorboardX.summary import scalar
    now = time.time()
    self._write([self._pb.Event(wall_time=now, step=step, summary=scalar(k, v))
                 for k, v in scalars.items()])

  def close(self) -> None:
    """Nothing to flush: every write is already on disk."""


# The parts of a run's wall time, in the order they happen (`TimeBreakdown`).
TIME_PARTS = ("setup", "compile_init", "init", "restore", "compile_chunk", "compile_evaluate",
              "chunks", "evaluations", "checkpoints", "logging", "finish")
# What each part counts, for `--help`-like texts and README.
TIME_PART_HELP = {
    "setup": "config and run-directory checks, demos, env, reward and program build",
    "compile_init": "compiling the init (+ prefill) program",
    "init": "running it",
    "restore": "reading the checkpoint of a resumed run",
    "compile_chunk": "compiling the chunk program",
    "compile_evaluate": "compiling the evaluation program (while the first chunk runs)",
    "chunks": "the chunks, on the device's timeline",
    "evaluations": "the evaluations, on the device's timeline",
    "checkpoints": "the host's share of checkpoints: the on-device copy (or, without room "
                   "for it, the copy to host memory) and waits for a background write",
    "logging": "metrics lines, TensorBoard, events, the progress bar",
    "finish": "saving the policy (summary.json, written last, is in no part)",
}
# The keys of a metrics line that are wall-clock measurements (they differ between two runs
# of one program).
BREAKDOWN_PREFIX = "time_"   # a metrics line's breakdown so far: time_<part> seconds
TIMING_KEYS = ("steps_per_sec", "chunk_seconds", "eval_seconds", "checkpoint_seconds",
               "wall_seconds", "seconds_to_first_chunk",
               *(BREAKDOWN_PREFIX + p for p in (*TIME_PARTS, "other")))


def breakdown_keys(parts: Mapping[str, float]) -> dict[str, float]:
  """A breakdown {part: seconds} as a metrics line's flat keys {"time_<part>": seconds}."""
  return {BREAKDOWN_PREFIX + k: v for k, v in parts.items()}


def breakdown_of(line: Mapping[str, Any]) -> dict[str, float]:
  """The breakdown so far that a metrics line holds ({} for a line without one)."""
  n = len(BREAKDOWN_PREFIX)
  return {k[n:]: v for k, v in line.items() if k.startswith(BREAKDOWN_PREFIX)
          and k[n:] in (*TIME_PARTS, "other")}


class TimeBreakdown:
  """Where a run's wall time goes, from its creation (train()'s start) on: seconds per part
  (TIME_PARTS), each second of the wall in at most one part; `summary()` adds "other",
  the wall time in none of them (dispatch, Python between the parts).

  The host loop waits for a device result only when it needs it, so the chunks' and
  evaluations' seconds are measured on the device's timeline as the host sees it: from when
  the device could start the work (its dispatch, or the end of the work queued before it)
  to when its result is ready (`device_interval`). Host work of another part done while a
  chunk runs (logging the previous chunk) is counted in that part and taken out of the
  chunk's interval, so the parts add up to the wall.
  """

  def __init__(self):
    self.start = time.perf_counter()
    self.seconds = dict.fromkeys(TIME_PARTS, 0.0)
    self.first_chunk_at: Optional[float] = None
    self._device_free = self.start   # when the work queued so far was last seen done
    self._host: list[tuple[float, float]] = []   # (start, end) of parts since then
    # What summary() adds beside the seconds: {key: a function giving its JSON value}
    # (train(): "trace_cache", what the trace cache did).
    self.notes: dict[str, Callable[[], Any]] = {}

  def add(self, part: str, seconds: float) -> None:
    self.seconds[part] += seconds

  @contextlib.contextmanager
  def part(self, name: str) -> Iterator[None]:
    """Counts the block's seconds in part `name`."""
    t = time.perf_counter()
    try:
      yield
    finally:
      end = time.perf_counter()
      self.add(name, end - t)
      self._host.append((t, end))

  def first_chunk(self) -> None:
    """Marks the dispatch of the run's first chunk (the first call only)."""
    if self.first_chunk_at is None:
      self.first_chunk_at = time.perf_counter() - self.start

  def device_interval(self, part: str, dispatched: float, ready: float) -> float:
    """Counts, in `part`, device work dispatched at `dispatched` whose result the host saw
    ready at `ready`: from max(dispatched, the end of the work before it) to `ready`,
    less the host seconds of other parts in that interval; returns those seconds."""
    start = max(dispatched, self._device_free)
    hidden = sum(max(0.0, min(end, ready) - max(t, start)) for t, end in self._host)
    seconds = max(0.0, ready - start - hidden)
    self._device_free, self._host = ready, []
    self.add(part, seconds)
    return seconds

  def summary(self) -> dict:
    """{"wall_seconds", "time_breakdown": {part: seconds, ..., "other"},
    "seconds_to_first_chunk"} as summary.json records them."""
    wall = time.perf_counter() - self.start
    parts = dict(self.seconds)
    parts["other"] = wall - sum(parts.values())
    return {"wall_seconds": wall, "time_breakdown": parts,
            "seconds_to_first_chunk": self.first_chunk_at,
            **{k: note() for k, note in self.notes.items()}}


def breakdown_text(summary: Mapping[str, Any]) -> str:
  """One line of `TimeBreakdown.summary()`: the wall and its parts over 0.05 s, largest
  first ("wall 95.1 s: chunks 60.2, compile_chunk 20.3, ..."), for the CLI's last line."""
  parts = sorted(((v, k) for k, v in summary["time_breakdown"].items() if abs(v) >= 0.05),
                 reverse=True)
  first = summary.get("seconds_to_first_chunk")
  return (f"wall {summary['wall_seconds']:.1f} s: " + ", ".join(f"{k} {v:.1f}" for v, k in parts)
          + (f" (first chunk at {first:.1f} s)" if first is not None else ""))


def _flatten(d: dict, prefix: str = "") -> dict:
  out = {}
  for k, v in d.items():
    if isinstance(v, dict):
      out.update(_flatten(v, prefix + k + "."))
    else:
      out[prefix + k] = v
  return out


def check_run_dir(out_dir: str, *, resume: bool, cfg: Any = None, seeds: int = 1,
                  reward_factors: Optional[Sequence[float]] = None,
                  env_reward_factors: Optional[Sequence[float]] = None,
                  cpu_devices: Optional[int] = None) -> None:
  """Refuses to overwrite: an existing non-empty dir needs resume; resume needs a run,
  and (given `cfg`) one whose stored config, seeds, factors and cpu_devices are these.

  Reads only: train() runs it before it locks or writes anything, so a refused trainer
  leaves an existing run directory exactly as it was.
  Raises:
    FileExistsError naming the directory, ConfigError naming the fields that differ from
    the stored config; nothing on disk is touched.
  """
  p = Path(out_dir)
  if p.exists() and not p.is_dir():
    raise FileExistsError(f"run directory {p} exists and is not a directory (nothing was "
                          "overwritten)")
  if resume:
    if not (p / "config.json").exists():
      raise FileExistsError(f"--resume: {p} holds no run (no config.json)")
    if cfg is not None:
      RunDir.check_stored_config(p / "config.json", cfg, seeds, _floats(reward_factors),
                                 _floats(env_reward_factors), cpu_devices)
  elif p.exists() and any(q.name != LOCK_FILE for q in p.iterdir()):   # our own lock aside
    raise FileExistsError(f"run directory {p} already exists and is not empty; pass --resume "
                          "to continue it, or choose another --out (nothing was overwritten)")


def _floats(values: Optional[Sequence[float]]) -> Optional[list[float]]:
  """Factors as config.json records them (None stays None)."""
  return None if values is None else [float(f) for f in values]


class RunDir:
  """Owns the files of one run directory."""

  def __init__(self, out_dir: str, *, cfg: Any, seeds: int, resume: bool, wandb: bool = False,
               checked: bool = False, reward_factors: Optional[Sequence[float]] = None,
               env_reward_factors: Optional[Sequence[float]] = None,
               cpu_devices: Optional[int] = None):
    """checked: `check_run_dir(out_dir, resume=resume, cfg=cfg, seeds=seeds, ...)` already
    passed, the stored config's comparison included (train() runs it before the env build,
    so a bad --out fails fast); else both run here.
    reward_factors, env_reward_factors: train()'s (checked) factors, or None.
    cpu_devices: train()'s (the CLI's --cpu-devices), recorded, None included (not split)."""
    from swil_jax.checkpoint import Checkpointer
    if not checked:
      check_run_dir(out_dir, resume=resume)
    self.path = Path(out_dir)
    self.state_bytes: Optional[int] = None   # one checkpoint's arrays; set by train()
    self.path.mkdir(parents=True, exist_ok=True)
    record = {"config": dataclasses.asdict(cfg), "seeds": seeds, "cpu_devices": cpu_devices}
    if reward_factors is not None:
      record["reward_factors"] = _floats(reward_factors)
    if env_reward_factors is not None:
      record["env_reward_factors"] = _floats(env_reward_factors)
    self.reward_factors = record.get("reward_factors")
    self.env_reward_factors = record.get("env_reward_factors")
    self.runs = seeds * (len(reward_factors) if reward_factors is not None else 1)
    cfg_path = self.path / "config.json"
    if resume:   # the stored config stays as written; train() logs the resume event
      if not checked:
        self.check_stored_config(cfg_path, cfg, seeds, self.reward_factors,
                                  self.env_reward_factors, cpu_devices)
      self._extend_total_steps(cfg_path, cfg)
    else:
      record.update(versions=package_versions(RUN_PACKAGES, missing="not installed"),
                    argv=sys.argv, created=time.strftime("%Y-%m-%dT%H:%M:%S"),
                    device=jax.devices()[0].device_kind)
      text = json.dumps(record, indent=2)
      with self._writes("the run's config", cfg_path, len(text)):
        fileio.atomic_write(cfg_path, text)
    self.checkpointer = Checkpointer(str(self.path / "checkpoints"), keep=cfg.keep_checkpoints)
    self.metrics_path = self.path / "metrics.jsonl"
    self._tb = None          # TensorBoard writer, opened on the first metrics line
    self._tb_purge_step = None
    self._wandb = None
    if wandb:
      try:
        import wandb as wandb_lib
      except ImportError:
        raise ConfigError("--wandb was given but the wandb package is not installed "
                          "(pip install wandb)")
      self._wandb = wandb_lib.init(project="swil_jax", config=record, dir=str(self.path),
                                   resume="allow")

  def _extend_total_steps(self, cfg_path: Path, cfg: Any) -> None:
    """A resume with a larger total_steps (checked) continues the run to that budget:
    config.json records the new budget (so a later plain resume keeps it) and an event
    the change. The train state does not depend on total_steps (only the number of chunks
    does), so the extended run is the run that had this budget from the start."""
    stored = json.loads(cfg_path.read_text())
    before = stored["config"].get("total_steps")
    if before == cfg.total_steps:
      return
    stored["config"] = dataclasses.asdict(cfg)
    text = json.dumps(stored, indent=2)
    with self._writes("the run's config", cfg_path, len(text)):
      fileio.atomic_write(cfg_path, text)
    self.log_event({"total_steps": cfg.total_steps, "stored_total_steps": before})

  @staticmethod
  def check_stored_config(cfg_path: Path, cfg: Any, seeds: int,
                           reward_factors: Optional[list[float]] = None,
                           env_reward_factors: Optional[list[float]] = None,
                           cpu_devices: Optional[int] = None) -> None:
    """The stored config, with defaults for fields added since it was written, must be cfg,
    apart from a total_steps at least the stored one (the run continued to a larger budget)."""
    try:
      stored = json.loads(cfg_path.read_text())
      stored_cfg = config_from_dict(stored["config"])
    except (OSError, ValueError, KeyError, TypeError) as e:
      raise ConfigError(f"--resume: cannot read the config in {cfg_path}: {e}") from None
    if cfg.total_steps >= stored_cfg.total_steps:
      stored_cfg = dataclasses.replace(stored_cfg, total_steps=cfg.total_steps)
    if (stored_cfg == cfg and stored.get("seeds") == seeds
        and stored.get("reward_factors") == reward_factors
        and stored.get("env_reward_factors") == env_reward_factors
        and stored.get("cpu_devices") == cpu_devices):
      return
    a, b = _flatten(dataclasses.asdict(stored_cfg)), _flatten(dataclasses.asdict(cfg))
    diff = [f"{k}: stored {a.get(k)!r}, given {b.get(k)!r}" for k in sorted(set(a) | set(b))
            if a.get(k) != b.get(k)]
    if stored.get("seeds") != seeds:
      diff.append(f"seeds: stored {stored.get('seeds')!r}, given {seeds!r}")
    if stored.get("reward_factors") != reward_factors:
      diff.append(f"reward_factors: stored {stored.get('reward_factors')!r}, "
                  f"given {reward_factors!r}")
    if stored.get("env_reward_factors") != env_reward_factors:
      diff.append(f"env_reward_factors: stored {stored.get('env_reward_factors')!r}, "
                  f"given {env_reward_factors!r}")
    if stored.get("cpu_devices") != cpu_devices:   # another device split rounds otherwise
      diff.append(f"cpu_devices: stored {stored.get('cpu_devices')!r}, given {cpu_devices!r}")
    raise ConfigError(f"--resume: the config differs from {cfg_path} ({'; '.join(diff)}); resume "
                      "with the stored config (no other flags than a larger --total_steps)")

  @contextlib.contextmanager
  def _writes(self, what: str, path: Path, nbytes: Optional[int] = None) -> Iterator[None]:
    """Turns a full-disk error inside the block into DiskFull with the numbers to fix it."""
    try:
      yield
    except DiskFull:
      raise
    except Exception as e:  # noqa: BLE001 -- only disk-full errors are translated
      if not is_disk_full(e):
        raise
      if hasattr(self, "checkpointer"):
        # A background checkpoint save writing at the same time is what filled the disk
        # (seen: its files took the last space while this line was written): its error,
        # with the checkpoint's size, is the one to act on.
        try:
          self.checkpointer.wait()
        except DiskFull as saving:
          raise saving from e
      size = f" ({nbytes} bytes)" if nbytes is not None and nbytes < 10_000 else (
          f" ({mb(nbytes)})" if nbytes is not None else "")
      ckpt = (f"; one checkpoint of this run takes up to {mb(self.state_bytes)} "
              f"(keep_checkpoints={self.checkpointer.keep}: up to "
              f"{mb((self.checkpointer.keep + 1) * self.state_bytes)} while one is saved)"
              if self.state_bytes and hasattr(self, "checkpointer") else "")
      raise DiskFull(f"no space left on device while writing {what} to {path}{size}: "
                     f"{mb(free_bytes(str(path)))} is free there{ckpt}; the files already "
                     "written are intact") from e

  def truncate_metrics(self, env_steps: int) -> list[dict]:
    """Keeps only metrics lines up to `env_steps` (the restored checkpoint); returns them."""
    if not self.metrics_path.exists():
      return []
    kept = []
    for raw in self.metrics_path.read_text().splitlines():
      try:
        line = json.loads(raw)
      except json.JSONDecodeError:
        break  # a line cut by a kill: drop it and everything after
      if line.get("env_steps", 0) > env_steps:
        break
      kept.append(line)
    text = "".join(json.dumps(x) + "\n" for x in kept)
    with self._writes("metrics.jsonl (cut back to the checkpoint)", self.metrics_path, len(text)):
      fileio.atomic_write(self.metrics_path, text)
    # TensorBoard: hide events the killed run wrote after this point.
    self._tb_purge_step = env_steps + 1
    return kept

  def _tensorboard(self) -> Optional[_TensorBoard]:
    if self._tb is None:
      try:
        import tensorboardX  # noqa: F401
      except ImportError:  # tensorboardX is a dependency; tolerate its absence
        self._tb = False
        return None
      self._tb = _TensorBoard(self.path / "tb", self._tb_purge_step)
    return self._tb or None

  def append_metrics(self, line: dict) -> None:
    text = json.dumps(line) + "\n"
    with self._writes(f"the metrics line of chunk {line.get('chunk')}", self.metrics_path,
                      len(text)):
      _append(self.metrics_path, text)
    step = line["env_steps"]
    scalars = {k: v for k, v in line.items() if isinstance(v, (int, float)) and k != "env_steps"}
    with self._writes("TensorBoard events", self.path / "tb"):
      tb = self._tensorboard()
      if tb is not None:
        tb.add_scalars(scalars, step)
    if self._wandb is not None:
      self._wandb.log(scalars, step=step)

  def log_event(self, event: dict) -> None:
    text = json.dumps(dict(event, time=time.strftime("%Y-%m-%dT%H:%M:%S"))) + "\n"
    path = self.path / "events.jsonl"
    with self._writes("an event", path, len(text)):
      _append(path, text)

  def finish(self, result: Any, *, timing: TimeBreakdown, expert: Any, obs_size: int,
             action_size: int) -> None:
    """Waits for the checkpoint in flight (its error, DiskFull included, is raised before
    the policy and summary.json exist), saves the policy and writes summary.json with
    `timing`'s breakdown (the policy's save counted as "finish"; the summary's own write,
    the last thing the run does, in none). The wait comes first
    because two orbax saves at once in one process (the background checkpoint and the
    policy) were seen to hang both."""
    with timing.part("checkpoints"):
      self.checkpointer.wait()
    with timing.part("finish"):
      self._save_policy(result, obs_size=obs_size, action_size=action_size)
    # after the part has closed, so that summary.json's "finish" holds the policy's save
    self._write_summary(result, timing=timing, expert=expert)

  def _save_policy(self, result: Any, *, obs_size: int, action_size: int) -> None:
    """policy/ (orbax) and policy.json."""
    import shutil

    import orbax.checkpoint as ocp

    from swil_jax.checkpoint import TMP_SUFFIX
    cfg = json.loads((self.path / "config.json").read_text())
    policy_dir = self.path / "policy"
    params = jax.device_get(result.policy_params)

    def remove_policy():   # a policy/ cut short, and orbax's temporary directory
      for p in [policy_dir, *self.path.glob("policy" + TMP_SUFFIX + "*")]:
        shutil.rmtree(p, ignore_errors=True)
    remove_policy()
    with self._writes("the policy", policy_dir, state_bytes(params)):
      try:
        with ocp.StandardCheckpointer() as ckpt:
          ckpt.save(str(policy_dir.resolve()), params)
      except BaseException:
        remove_policy()
        raise
    # "seeds": the policy checkpoint's rows (all runs of a reward_factors run)
    text = json.dumps({"env": cfg["config"]["env"], "sac": cfg["config"]["sac"],
                       "seeds": self.runs, "obs_size": obs_size, "action_size": action_size},
                      indent=2)
    with self._writes("policy.json", self.path / "policy.json", len(text)):
      fileio.atomic_write(self.path / "policy.json", text)

  def _write_summary(self, result: Any, *, timing: TimeBreakdown, expert: Any) -> None:
    """summary.json; then closes TensorBoard and wandb."""
    cfg = json.loads((self.path / "config.json").read_text())
    times = timing.summary()
    parts = times["time_breakdown"]
    summary = {
        "env_steps": result.metrics[-1]["env_steps"] if result.metrics else None,
        "eval_return_mean_per_seed": (result.eval_returns.mean(axis=1).tolist()
                                      if result.eval_returns is not None else None),
        "eval_return_std_per_seed": (result.eval_returns.std(axis=1).tolist()
                                     if result.eval_returns is not None else None),
        "normalized_return_per_seed": (result.normalized_return.tolist()
                                       if result.normalized_return is not None else None),
        "expert_return": expert.return_mean, "demos": expert.directory,
        # per-seed lists above: run a * seeds + j is seed j with reward_factors[a]
        "seeds": cfg["seeds"], "reward_factors": self.reward_factors,
        "env_reward_factors": self.env_reward_factors,
        # compiling init + prefill and running them (or restoring a checkpoint)
        "init_seconds": parts["compile_init"] + parts["init"] + parts["restore"],
        "chunk_compile_seconds": parts["compile_chunk"],
        "train_seconds": float(sum(m["chunk_seconds"] for m in result.metrics)),
        # this process's wall time and its parts (a resumed run: since the resume)
        **times,
        "compile_cache": jax.config.jax_compilation_cache_dir or None,
        "device": jax.devices()[0].device_kind,
        # the devices the final train state is spread over (sharding.plan's layout)
        "state_devices": state_devices(result.state),
    }
    if self.reward_factors is not None:   # the per-seed lists above, split by arm
      summary["arms"] = split_arms(summary, self.reward_factors, self.env_reward_factors,
                                   cfg["seeds"])
    text = json.dumps(summary, indent=2)
    with self._writes("summary.json", self.path / "summary.json", len(text)):
      fileio.atomic_write(self.path / "summary.json", text)
    if self._tb:
      self._tb.close()
    if self._wandb is not None:
      self._wandb.finish()


def state_devices(state: Any) -> int:
  """How many devices hold the arrays of `state` (1 on one device; the devices of the seed
  or env mesh when sharded)."""
  return len({d for x in jax.tree.leaves(state) if isinstance(x, jax.Array)
              for d in x.sharding.device_set})


def eval_text(eval_return: Optional[float | Mapping[str, float]]) -> str:
  """The progress bar's eval return: "-" before the first evaluation, the mean over the
  runs ("45.8"), or with arms each arm's mean ("swil 45.8, zero 1.5, flipped -3.5")."""
  if eval_return is None:
    return "-"
  if isinstance(eval_return, Mapping):
    return ", ".join(f"{name} {value:.1f}" for name, value in eval_return.items())
  return f"{eval_return:.1f}"


class Progress:
  """A one-line progress bar on stderr: env steps, steps/s, latest eval return (each arm's
  in a run with arms: `eval_text`)."""

  def __init__(self, total: int, *, enabled: bool = True):
    self.total, self.enabled = total, enabled and sys.stderr is not None
    self.t0 = time.time()

  def update(self, steps: int, steps_per_sec: float,
             eval_return: Optional[float | Mapping[str, float]]) -> None:
    if not self.enabled:
      return
    frac = min(1.0, steps / max(self.total, 1))
    bar = "#" * int(30 * frac) + "." * (30 - int(30 * frac))
    ev = eval_text(eval_return)
    sys.stderr.write(f"\r[{bar}] {steps}/{self.total} env steps | {steps_per_sec:,.0f} steps/s"
                     f" | eval return {ev} | {time.time() - self.t0:.0f}s")
    sys.stderr.flush()

  def close(self) -> None:
    if self.enabled:
      sys.stderr.write("\n")

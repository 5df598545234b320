"""Orbax checkpoints of the full train state: atomic, checksummed, with fallback.

A checkpoint holds the flattened leaves of the (seed-batched) TrainState plus a
small JSON of host-side progress (chunk index, env steps). Leaves are saved as a
flat dict, so any pytree (brax/MJX env states included) round-trips exactly as
long as the caller supplies a template of the same structure: concrete arrays, or
the `jax.ShapeDtypeStruct`s of `jax.eval_shape` (so resuming needs no run of the
init program). PRNG key arrays are stored as their raw uint32 data, with the
key implementation's name in the JSON. Orbax refuses to save arrays with zero size (MJX
pipeline states hold several, e.g. `act` and `sensordata` of models without actuators'
state or sensors), so those leaves are left out of the arrays and listed in the JSON
with their shape and dtype; restoring rebuilds them from the template, which must give
them the same shape and dtype (a zero-size array holds no values, so this is exact).

Safety, as measured with orbax-checkpoint 0.12.13 on a local filesystem:

- Atomic writes. Orbax writes step `N` into `N.orbax-checkpoint-tmp`, writes
  `commit_success.txt` into it, then renames it to `N` (`AtomicRenameTemporaryPath`,
  a POSIX directory rename). A write killed before the rename leaves only the tmp
  directory, which `all_steps()` ignores; the next save of the same step removes
  it, and `Checkpointer` also removes leftovers when it opens the directory
  (orbax's own `cleanup_tmp_directories` option left them in place when tried).
  The rename is not followed by an fsync of the parent directory, so this is
  safe against a killed process, not against a power cut.
- Corruption. Orbax keeps no checksums: flipping one byte of a zstd-compressed
  array chunk restored *silently wrong* values (seen: a sum of 498808 instead of
  499500). So every saved leaf's CRC-32 goes into the JSON and is checked on
  restore. Truncated, emptied or deleted files fail inside orbax/tensorstore
  (DATA_LOSS, OUT_OF_RANGE, JSONDecodeError, FileNotFoundError); either way the
  checkpoint is skipped with a warning in favour of the previous one, and the
  unreadable newer ones are moved to `<directory>_corrupt/` (kept for inspection,
  and out of the way: orbax refuses to save a step that already exists).
- Staged saves (`Checkpointer.stage`, what train() uses): the state is copied into fresh
  device buffers, which the background writer then copies to host memory and writes, so
  the caller may donate the state's own buffers at once.
- Asynchronous saves (`Checkpointer.save_async`): the state is copied to host memory
  before `save_async` returns (on a CPU, where `jax.device_get` may return a view of the
  device buffer, into a fresh array), so the chunk that runs next may take the device
  buffers (buffer donation) or change them without reaching the copy; one background
  thread then computes the CRCs and runs the same orbax save as `save`. That save is
  orbax's synchronous one run in that thread rather than orbax's own asynchronous mode,
  because the checksums of every array go into the step's JSON, which orbax writes in the
  same atomic step directory: in orbax's mode they would be computed in the caller's
  thread. One save is in flight at a time: `save_async`, `save`, `steps`, the restores and
  `close` first wait for it (`wait`), which also re-raises its error (DiskFull included).
  An interrupted background save is the interrupted write above: the step never appears
  and the previous steps stay restorable.
- Retention: the last `keep` steps (orbax `max_to_keep`); older ones are deleted
  after each save, so `keep + 1` exist while one is written.
- A full disk (measured on a size-limited tmpfs: tensorstore raises ValueError
  "RESOURCE_EXHAUSTED ... No space left on device [os_error_code='28']"). `save`
  removes the half-written step, so the space it took is free again and the
  previous steps are untouched, and raises `DiskFull` naming the directory, the
  size of a checkpoint (`state_bytes`) and the free space.
"""
import concurrent.futures
import errno
import glob
import os
import shutil
import time
import warnings
import zlib
from typing import Any, Optional

import jax
import numpy as np
import orbax.checkpoint as ocp

TMP_SUFFIX = ".orbax-checkpoint-tmp"
_INTEGRITY = "_integrity"   # reserved key of the meta JSON


class CheckpointError(RuntimeError):
  """No checkpoint of a run could be restored."""


class DiskFull(OSError):
  """A write of the run directory met a full disk (or quota); what was there is intact."""

  def __init__(self, message: str):
    super().__init__(errno.ENOSPC, message)

  def __str__(self) -> str:
    return self.strerror


_FULL_ERRNOS = (errno.ENOSPC, errno.EDQUOT)
_FULL_TEXT = ("No space left on device", "Disk quota exceeded",
              *(f"os_error_code='{n}'" for n in _FULL_ERRNOS))


def is_disk_full(e: BaseException) -> bool:
  """Whether `e` (or an exception it was raised from) is ENOSPC / EDQUOT.

  Python file writes raise OSError with the errno; tensorstore (orbax) raises a
  ValueError whose text carries `os_error_code='28'`.
  """
  seen = set()
  while e is not None and id(e) not in seen:
    seen.add(id(e))
    if isinstance(e, DiskFull) or (isinstance(e, OSError) and e.errno in _FULL_ERRNOS):
      return True
    if any(t in str(e) for t in _FULL_TEXT):
      return True
    e = e.__cause__ or e.__context__
  return False


def state_bytes(tree: Any) -> int:
  """Bytes of a checkpoint's arrays: the leaves' sizes (concrete or ShapeDtypeStruct).

  Orbax compresses the arrays, so the files are at most about this size (measured in
  docs/cluster.md); PRNG keys count as their uint32 data.
  """
  total = 0
  for t in jax.tree.leaves(tree):
    if is_key(t):
      t = jax.eval_shape(jax.random.key_data, t)
    total += int(np.prod(t.shape, dtype=np.int64)) * np.dtype(t.dtype).itemsize
  return total


def free_bytes(path: str) -> Optional[int]:
  """Free bytes on the filesystem holding `path` (or its nearest existing parent)."""
  path = os.path.abspath(path)
  while not os.path.exists(path) and os.path.dirname(path) != path:
    path = os.path.dirname(path)
  try:
    return shutil.disk_usage(path).free
  except OSError:
    return None


def mb(n: Optional[float]) -> str:
  """A byte count for messages: '12.3 MB' (10^6 bytes)."""
  return "unknown" if n is None else f"{n / 1e6:.1f} MB"


def is_key(x: Any) -> bool:
  return hasattr(x, "dtype") and jax.dtypes.issubdtype(x.dtype, jax.dtypes.prng_key)


def _name(i: int) -> str:
  return f"{i:05d}"


def _crc(x: np.ndarray) -> int:
  return zlib.crc32(np.ascontiguousarray(x).view(np.uint8).reshape(-1))


def _spec(x: Any) -> list:
  """[dtype, shape] of an array or ShapeDtypeStruct, as the JSON records a zero-size leaf."""
  return [np.dtype(x.dtype).name, list(x.shape)]


def _split(tree: Any) -> tuple[list[tuple[str, Any]], dict[str, str], dict[str, list]]:
  """[(name, leaf)] of the leaves with data (key leaves as their raw data), {name: key
  impl} for PRNG key leaves, {name: [dtype, shape]} of the zero-size leaves."""
  impls, empty, named = {}, {}, []
  for i, x in enumerate(jax.tree.leaves(tree)):
    if is_key(x):
      impls[_name(i)] = str(jax.random.key_impl(x))
      x = jax.random.key_data(x)
    if x.size == 0:
      empty[_name(i)] = _spec(x)
    else:
      named.append((_name(i), x))
  return named, impls, empty


def _host_copies(named: list[tuple[str, Any]]) -> dict[str, np.ndarray]:
  """{name: host array}: one `jax.device_get` of all leaves (the transfers run together),
  and where device_get may return memory someone else holds (`_may_alias`), a copy."""
  host = jax.device_get([x for _, x in named])
  return {name: np.array(h, copy=True) if _may_alias(x) else np.asarray(h)
          for (name, x), h in zip(named, host)}


def _to_saveable(tree: Any) -> tuple[dict[str, np.ndarray], dict[str, str], dict[str, list]]:
  """Flat {name: host array} of the leaves with data, {name: key impl} for PRNG key
  leaves, and {name: [dtype, shape]} of the zero-size leaves (kept out of the arrays).

  The host arrays are copies that nothing else holds: one `jax.device_get` of all leaves
  (the transfers run together), and on a CPU device, whose `device_get` may return a
  read-only view of the device buffer itself, a copy of that view. So an asynchronous save
  of them stays the state as it was when this returned, whatever later happens to the
  device buffers (a donating chunk reuses them).
  """
  named, impls, empty = _split(tree)
  return _host_copies(named), impls, empty


@jax.jit
def _copy_leaves(leaves: list) -> list:
  """Fresh device buffers holding `leaves`' values (same shardings): one program for the
  whole state, compiled once per state structure, where a copy per leaf compiles one
  program per leaf shape."""
  return [jax.numpy.copy(x) for x in leaves]


class _OnDevice:
  """A state's leaves copied into fresh device buffers that only this object holds
  (`Checkpointer.stage`): what a save writes, before its copy to host memory. `take`
  hands them over once and drops them, so the device memory is freed as soon as the
  background writer has copied them to the host."""

  def __init__(self, named: list[tuple[str, Any]]):
    self._named: Optional[list[tuple[str, Any]]] = named

  def take(self) -> dict[str, np.ndarray]:
    named, self._named = self._named, None
    if named is None:
      raise RuntimeError("a staged checkpoint was written twice")
    return _host_copies(named)


def _nbytes_per_device(named: list[tuple[str, Any]]) -> dict[Any, int]:
  """Bytes each device holds of the leaves (a sharded leaf counts its shards)."""
  out: dict[Any, int] = {}
  for _, x in named:
    if isinstance(x, jax.Array):
      for shard in x.addressable_shards:
        out[shard.device] = out.get(shard.device, 0) + shard.data.nbytes
  return out


def has_room_for_copy(named: list[tuple[str, Any]], *, headroom: float = 0.9) -> bool:
  """Whether every device holding the leaves reports free memory (`memory_stats`) for a
  second copy of its part within `headroom` of its limit; a device without memory
  statistics (a CPU: host memory) counts as having room. A host (numpy) leaf needs none."""
  for device, need in _nbytes_per_device(named).items():
    stats = device.memory_stats() if hasattr(device, "memory_stats") else None
    if not stats or "bytes_limit" not in stats:
      continue
    free = headroom * stats["bytes_limit"] - stats.get("bytes_in_use", 0)
    if need > free:
      return False
  return True


def _may_alias(x: Any) -> bool:
  """Whether device_get of `x` may return memory someone else holds: a jax array on a CPU
  device (a view of its buffer), or a host array (itself, which its owner may change)."""
  if not isinstance(x, jax.Array):
    return True
  return any(d.platform == "cpu" for d in x.sharding.device_set)


def _abstract(template: Any) -> dict[str, jax.ShapeDtypeStruct]:
  """What orbax should read for each leaf of `template` (concrete or abstract)."""
  out = {}
  for i, t in enumerate(jax.tree.leaves(template)):
    if is_key(t):
      t = jax.eval_shape(jax.random.key_data, t)
    out[_name(i)] = jax.ShapeDtypeStruct(tuple(t.shape), np.dtype(t.dtype))
  return out


def _impl_of(t: Any) -> str:
  """The key implementation of a key leaf; for an abstract one, JAX's default."""
  try:
    return str(jax.random.key_impl(t))
  except TypeError:  # a ShapeDtypeStruct: checkpoints older than the stored impl names
    return str(jax.random.key_impl(jax.random.key(0)))


def _stored_arrays(template: Any, integrity: Optional[dict]) -> dict[str, jax.ShapeDtypeStruct]:
  """What orbax should read of a checkpoint whose JSON holds `integrity`, into `template`:
  its leaves with data. Raises ValueError where the checkpoint's leaf count or zero-size
  leaves differ from the template's (the train state's structure changed)."""
  want = _abstract(template)
  empty = (integrity or {}).get("empty", {})
  count = (integrity or {}).get("num_leaves")
  if count is not None and count != len(want):
    raise ValueError(f"checkpoint has {count} arrays, the train state has {len(want)}")
  for name, spec in want.items():
    is_empty = 0 in spec.shape
    if name in empty and empty[name] != _spec(spec):
      dtype, shape = empty[name]
      raise ValueError(f"checkpoint array {name} is {dtype}{shape}, "
                       f"expected {spec.dtype}{list(spec.shape)}")
    if is_empty and name not in empty:
      raise ValueError(f"checkpoint array {name} has data, expected the zero-size "
                       f"{spec.dtype}{list(spec.shape)}")
  return {name: spec for name, spec in want.items() if name not in empty}


def _from_saved(template: Any, saved: dict[str, Any], integrity: Optional[dict]) -> Any:
  leaves, treedef = jax.tree.flatten(template)
  empty = (integrity or {}).get("empty", {})
  if len(saved) + len(empty) != len(leaves):
    raise ValueError(f"checkpoint has {len(saved) + len(empty)} arrays, the train state has "
                     f"{len(leaves)}")
  checksums = (integrity or {}).get("crc32", {})
  impls = (integrity or {}).get("key_impls", {})
  out = []
  for i, t in enumerate(leaves):
    name = _name(i)
    want = _abstract([t])[_name(0)]
    # A zero-size leaf holds no values: rebuilt from its shape and dtype (_stored_arrays
    # checked that they are the saved ones).
    x = np.zeros(want.shape, want.dtype) if name in empty else np.asarray(saved[name])
    if tuple(x.shape) != tuple(want.shape) or x.dtype != want.dtype:
      raise ValueError(f"checkpoint array {name} is {x.dtype}{list(x.shape)}, "
                       f"expected {want.dtype}{list(want.shape)}")
    if name in checksums and _crc(x) != checksums[name]:
      raise ValueError(f"checkpoint array {name} ({x.dtype}{list(x.shape)}) fails its CRC-32 "
                       "check: the file is corrupt")
    if is_key(t):
      impl = impls.get(name) or _impl_of(t)
      key = jax.random.wrap_key_data(jax.numpy.asarray(x), impl=impl)
      if key.dtype != t.dtype:
        raise ValueError(f"checkpoint key {name} is {key.dtype}, expected {t.dtype}")
      out.append(key)
    else:
      out.append(jax.numpy.asarray(x))
  return jax.tree.unflatten(treedef, out)


class Checkpointer:
  """Keeps the last `keep` checkpoints of a run under `directory`.

  Args:
    directory: where step directories `1/`, `2/`, ... live (created if missing).
    keep: how many of the newest steps to keep.
  """

  def __init__(self, directory: str, *, keep: int = 3):
    if not isinstance(keep, int) or keep < 1:
      raise ValueError(f"keep must be a positive integer, got {keep!r}")
    self.directory = os.path.abspath(directory)
    self.corrupt_directory = self.directory + "_corrupt"
    self.keep = keep
    os.makedirs(self.directory, exist_ok=True)
    for name in os.listdir(self.directory):   # writes killed before their rename
      if TMP_SUFFIX in name:
        shutil.rmtree(os.path.join(self.directory, name), ignore_errors=True)
    options = ocp.CheckpointManagerOptions(max_to_keep=keep, create=True,
                                           enable_async_checkpointing=False)
    self._manager = ocp.CheckpointManager(self.directory, options=options)
    self._writer = concurrent.futures.ThreadPoolExecutor(
        max_workers=1, thread_name_prefix="swil_jax-checkpoint")
    self._in_flight: Optional[concurrent.futures.Future] = None
    self.in_flight_step: Optional[int] = None   # the step save_async is writing

  def steps(self) -> list[int]:
    """The finalized steps on disk, oldest first (after the save in flight, if any)."""
    self.wait()
    return sorted(self._manager.all_steps())

  def save(self, step: int, state: Any, meta: dict[str, Any]) -> None:
    """Saves synchronously: returns once step `step` is complete (renamed) on disk."""
    self._write(step, *self.snapshot(state, meta))

  def save_async(self, step: int, state: Any, meta: dict[str, Any]) -> None:
    """Starts saving step `step`; returns once `state` is copied to host memory.

    The write (CRCs, orbax's save, its atomic rename, retention) runs in a background
    thread; `wait` blocks until it is on disk and raises its error (DiskFull as `save`
    raises it). The save in flight before this one is waited for first, so a failed
    earlier save raises here, before anything of this one is done.
    """
    self.write_async(step, self.snapshot(state, meta))

  def snapshot(self, state: Any, meta: dict[str, Any]) -> tuple:
    """What a save of `state` writes, copied to host memory (after the save in flight):
    `save_async`'s first half, for a caller with work to do between the copy and the
    write. (train() uses `stage`, which leaves the copy to host memory to the writer.)"""
    self.wait()
    if _INTEGRITY in meta:
      raise ValueError(f"meta key {_INTEGRITY!r} is reserved")
    return (*_to_saveable(state), dict(meta))

  def stage(self, state: Any, meta: dict[str, Any]) -> tuple:
    """What a save of `state` writes, as `snapshot` gives it, except that the leaves are
    first copied into fresh device buffers (one jitted copy of all leaves, dispatched
    asynchronously: it returns before the copies finish) and go to host memory in the
    background writer (`write_async`), while the device runs what the caller dispatches
    next, a chunk that donates `state`'s buffers included (its launch waits for the
    copies that read them). It takes a second copy of the state's device memory until the
    writer has copied it out; a device without room for it (`has_room_for_copy`) gets
    `snapshot`'s synchronous copy to host memory instead."""
    self.wait()
    if _INTEGRITY in meta:
      raise ValueError(f"meta key {_INTEGRITY!r} is reserved")
    named, impls, empty = _split(state)
    if not has_room_for_copy(named):
      return _host_copies(named), impls, empty, dict(meta)
    on_device = [i for i, (_, x) in enumerate(named) if isinstance(x, jax.Array)]
    fresh = dict(zip(on_device, _copy_leaves([named[i][1] for i in on_device])))
    copies = [(name, fresh[i] if i in fresh else np.array(x, copy=True))
              for i, (name, x) in enumerate(named)]
    return _OnDevice(copies), impls, empty, dict(meta)

  def write_async(self, step: int, snapshot: tuple) -> None:
    """`save_async`'s second half: writes a `snapshot` (or a `stage`) as step `step` in
    the background."""
    self.wait()
    self.in_flight_step = step
    self._in_flight = self._writer.submit(self._write, step, *snapshot)

  def wait(self) -> None:
    """Blocks until the save in flight (if any) is on disk; re-raises its error."""
    future, self._in_flight = self._in_flight, None
    self.in_flight_step = None
    if future is not None:
      future.result()

  def raise_if_failed(self) -> None:
    """Raises the error of a background save that has failed; returns at once otherwise."""
    if self._in_flight is not None and self._in_flight.done():
      self.wait()

  def _write(self, step: int, arrays: Any, impls: dict[str, str],
             empty: dict[str, list], meta: dict[str, Any]) -> None:
    """Writes step `step` of host arrays (or of a stage's device copies, copied to host
    memory first) and returns once it is renamed into place; on an error the half-written
    step is removed (DiskFull for a full disk)."""
    if isinstance(arrays, _OnDevice):
      arrays = arrays.take()
    integrity = {"crc32": {k: _crc(v) for k, v in arrays.items()}, "key_impls": impls,
                 "empty": empty, "num_leaves": len(arrays) + len(empty)}
    args = ocp.args.Composite(state=ocp.args.StandardSave(arrays),
                              meta=ocp.args.JsonSave(dict(meta, **{_INTEGRITY: integrity})))
    try:
      self._manager.save(step, args=args, force=True)
      self._manager.wait_until_finished()
    except Exception as e:  # noqa: BLE001 -- undo the half-written step, then re-raise
      self._discard_unfinished(step)
      if not is_disk_full(e):
        raise
      need = sum(a.nbytes for a in arrays.values())
      kept = sorted(self._manager.all_steps())   # not steps(): this may be the save in flight
      raise DiskFull(
          f"no space left on device while saving checkpoint {step} to {self.directory}: a "
          f"checkpoint of this run takes up to {mb(need)} ({len(arrays)} arrays; orbax "
          f"compresses them), {mb(free_bytes(self.directory))} is free there now, and with "
          f"keep_checkpoints={self.keep} up to {self.keep + 1} checkpoints exist while one is "
          f"saved ({mb((self.keep + 1) * need)}). The half-written checkpoint was removed; "
          + (f"the previous checkpoints ({', '.join(map(str, kept))}) are intact"
             if kept else "there is no earlier checkpoint")) from e

  def _discard_unfinished(self, step: int) -> None:
    """Removes what a failed save of `step` left (its tmp directory), so it frees the space.

    Orbax's (and tensorstore's) writer threads can still be finishing failed writes when
    the exception reaches us, and may re-create files in the tmp directory after a first
    removal (seen on CI: `8.orbax-checkpoint-tmp` left behind). So: wait for the manager,
    then remove until the directory stays absent for several consecutive checks.
    """
    try:
      self._manager.wait_until_finished()
    except Exception:  # noqa: BLE001 -- the failed write's own error, already being handled
      pass
    pattern = os.path.join(glob.escape(self.directory), f"{step}{TMP_SUFFIX}*")
    absent, deadline = 0, time.monotonic() + 10.0
    while absent < 5 and time.monotonic() < deadline:
      found = glob.glob(pattern)
      for p in found:
        shutil.rmtree(p, ignore_errors=True)
      absent = 0 if found else absent + 1
      time.sleep(0.02)
    self._manager.reload()

  def restore(self, step: int, template: Any) -> tuple[Any, dict[str, Any]]:
    """Restores one step into the structure of `template`; raises if it is unreadable.

    The JSON is read first: it names the zero-size leaves, which orbax holds no arrays of.
    """
    self.wait()
    meta = dict(self._manager.restore(
        step, args=ocp.args.Composite(meta=ocp.args.JsonRestore()))["meta"])
    integrity = meta.pop(_INTEGRITY, None)
    wanted = _stored_arrays(template, integrity)
    saved = self._manager.restore(
        step, args=ocp.args.Composite(state=ocp.args.StandardRestore(wanted)))["state"]
    return _from_saved(template, saved, integrity), meta

  def restore_latest(self, template: Any) -> Optional[tuple[int, Any, dict[str, Any]]]:
    """Restores the newest readable checkpoint; older ones are tried on failure.

    Steps newer than the one restored (unreadable ones) are moved to
    `corrupt_directory`, each with a warning, so that training can save them anew.

    Args:
      template: a pytree of arrays or ShapeDtypeStructs with the train state's structure.
    Returns:
      (step, state, meta), or None when there is no checkpoint at all.
    Raises:
      CheckpointError if checkpoints exist but none can be read (nothing is moved).
    """
    steps = self.steps()   # after the save in flight
    errors: list[tuple[int, str]] = []
    for step in reversed(steps):
      try:
        state, meta = self.restore(step, template)
      except Exception as e:  # noqa: BLE001 -- any unreadable checkpoint falls back
        errors.append((step, f"{type(e).__name__}: {str(e)[:300]}"))
        continue
      for bad, why in errors:
        moved = self._quarantine(bad)
        warnings.warn(f"checkpoint {os.path.join(self.directory, str(bad))} could not be "
                      f"restored ({why}); moved it to {moved} and resumed from step {step}",
                      stacklevel=2)
      return step, state, meta
    if steps:
      raise CheckpointError(
          f"none of the {len(steps)} checkpoints under {self.directory} could be restored "
          "(nothing was changed):\n" + "\n".join(f"  step {s}: {why}" for s, why in errors))
    return None

  def _quarantine(self, step: int) -> str:
    os.makedirs(self.corrupt_directory, exist_ok=True)
    dest = os.path.join(self.corrupt_directory, str(step))
    if os.path.exists(dest):
      dest += time.strftime("-%Y%m%d-%H%M%S")
    shutil.move(os.path.join(self.directory, str(step)), dest)
    self._manager.reload()
    return dest

  def close(self) -> None:
    """Waits for the save in flight (raising its error), then closes the manager."""
    try:
      self.wait()
    finally:
      self._writer.shutdown(wait=True)
      self._manager.close()

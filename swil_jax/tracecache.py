"""A run's programs (init, chunk, evaluate) traced once per configuration, kept on disk.

JAX's persistent compilation cache (`cli.use_compile_cache`) skips XLA's compile on a
second run of a configuration, but that run still traces its Python into a jaxpr and
lowers it to StableHLO before the cache is looked up: on a 2-core CPU that is most of the
seconds a cached `--preset probe` run takes to its first chunk. Here each program is
exported (`jax.export`) as a function of its arguments' leaves, written under
`<directory>/<key>/`, and read back by a later run with the same key instead of being
traced. Both runs compile the same exported module (`jax.jit(exported.call)`), so they
lower to the same HLO and the compilation cache serves the second one.

The key (`run_key`) is a SHA-256 of what a trace reads: the files of the swil_jax
package, the versions of the packages a trace runs (jax, jaxlib, flax, optax, brax,
mujoco, mujoco-mjx, numpy), the JAX flags that change a trace, XLA_FLAGS, the devices,
the config, the seeds and arm factors. Each program file also holds the shapes, dtypes
and tree structure of the arguments it was traced for; a call with others, an absent
or unreadable file, traces anew (and rewrites the file). A program stays a plain
`jax.jit` (`Program` with no store) on multi-device layouts, whose shardings the files
do not hold, and where jax.export cannot serialize (no `flatbuffers`).
"""
import dataclasses
import hashlib
import importlib.metadata
import json
import os
import pickle
import tempfile
import warnings
from pathlib import Path
from typing import Any, Callable, Optional, Sequence

import jax

# Package versions a trace depends on (the env's model, the learner's modules, the ops).
_PACKAGES = ("jax", "jaxlib", "flax", "optax", "brax", "mujoco", "mujoco-mjx", "numpy")
# JAX flags that change what a trace produces.
_FLAGS = ("jax_enable_x64", "jax_default_matmul_precision", "jax_numpy_rank_promotion",
          "jax_numpy_dtype_promotion", "jax_default_prng_impl", "jax_threefry_partitionable",
          "jax_dynamic_shapes")
_FORMAT = 1   # of a program file; another value reads as absent


def _package_digest() -> str:
  """SHA-256 over the swil_jax package's files (path and bytes, __pycache__ skipped)."""
  root = Path(__file__).resolve().parent
  h = hashlib.sha256()
  for p in sorted(root.rglob("*")):
    if p.is_file() and "__pycache__" not in p.parts:
      h.update(str(p.relative_to(root)).encode() + b"\0")
      h.update(p.read_bytes())
  return h.hexdigest()


def run_key(cfg_json: str, *, seeds: int, factors: Optional[Sequence[float]],
            env_factors: Optional[Sequence[float]]) -> str:
  """The key of a run's programs: equal keys trace to equal programs (module docstring)."""
  versions = {}
  for name in _PACKAGES:
    try:
      versions[name] = importlib.metadata.version(name)
    except importlib.metadata.PackageNotFoundError:
      versions[name] = None
  devices = [(d.platform, d.device_kind) for d in jax.devices()]
  parts = {"format": _FORMAT, "package": _package_digest(), "versions": versions,
           "flags": {f: str(getattr(jax.config, f, None)) for f in _FLAGS},
           "xla_flags": os.environ.get("XLA_FLAGS", ""), "devices": devices,
           "config": cfg_json, "seeds": seeds,
           "factors": list(factors) if factors is not None else None,
           "env_factors": list(env_factors) if env_factors is not None else None}
  return hashlib.sha256(json.dumps(parts, sort_keys=True).encode()).hexdigest()[:32]


def can_export() -> Optional[str]:
  """None where jax.export can serialize here, else why not (for the run's note)."""
  try:
    import flatbuffers  # noqa: F401 -- jax.export's serialization needs it
  except ImportError:
    return "jax.export's serialization needs the flatbuffers package"
  return None


def _avals(leaves: Sequence[Any]) -> list[tuple]:
  """(shape, dtype, weak type) of each leaf (an array or a Python scalar)."""
  return [(tuple(a.shape), str(a.dtype), bool(a.weak_type)) for a in map(jax.typeof, leaves)]


@dataclasses.dataclass
class Store:
  """The directory of one run key's program files (`<directory>/<key>/<name>.program`)."""
  directory: str
  key: str

  def path(self, name: str) -> Path:
    return Path(self.directory) / self.key / f"{name}.program"

  def read(self, name: str) -> Optional[dict]:
    """The stored program `name`, or None where it is absent or unreadable."""
    try:
      with open(self.path(name), "rb") as f:
        entry = pickle.load(f)
    except (FileNotFoundError, NotADirectoryError):
      return None
    except Exception as e:  # noqa: BLE001 -- an unreadable file is traced anew
      warnings.warn(f"trace cache: {self.path(name)} is unreadable ({type(e).__name__}); "
                    "tracing the program again", stacklevel=3)
      return None
    return entry if isinstance(entry, dict) and entry.get("format") == _FORMAT else None

  def write(self, name: str, entry: dict) -> None:
    """Writes `entry` atomically (a temporary file renamed into place); a failed write
    leaves the cache as it was and the run goes on (the program is in memory)."""
    path = self.path(name)
    try:
      path.parent.mkdir(parents=True, exist_ok=True)
      fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{name}.")
      try:
        with os.fdopen(fd, "wb") as f:
          pickle.dump(entry, f)
        os.chmod(tmp, 0o644)   # mkstemp's 0600: readable like the compilation cache's files
        os.replace(tmp, path)
      except BaseException:
        os.unlink(tmp)
        raise
    except OSError as e:
      warnings.warn(f"trace cache: could not write {path} ({e}); the next run traces "
                    "this program again", stacklevel=3)


class Program:
  """One of a pipeline's jitted functions, traced at most once and compiled at most once.

  `out_info(*args)`: its outputs' ShapeDtypeStructs; `compile(*args)`: compiles it for
  arguments like `args`; calling it runs the compiled program (compiling on the first
  call). With a `Store` the trace and lowering come from the store's file where one
  matches `args` (else the function is exported and the file written); without one, or
  where jax.export refuses the function (a warning; `not_exported` says why), it is `fn`
  (jit's trace, lower and compile; a call goes through jit's dispatch, which reuses what
  `compile` compiled and places arguments as the layout's shardings ask).

  Args:
    fn: the jitted function (a `Pipeline` field).
    name: its file name in the store.
    store: where exported programs are kept, or None (plain jit).
    donate_first: the first argument's buffers are donated (the chunk's state).
  """

  def __init__(self, fn: Callable, name: str, store: Optional[Store], *,
               donate_first: bool = False):
    self.fn, self.name, self.store, self.donate_first = fn, name, store, donate_first
    self.hit: Optional[bool] = None   # whether the store held the program (None: no store)
    self.not_exported: Optional[str] = None   # why jax.export refused it (then plain jit)
    self._traced: Any = None          # plain jit: fn.trace(...)
    self._entry: Optional[dict] = None   # store: the exported program and its trees
    self._exported: Any = None
    self._compiled: Any = None

  def _prepare(self, args: tuple) -> None:
    if self.store is None:
      if self._traced is None:
        self._traced = self.fn.trace(*args)
      return
    if self._exported is not None:
      return
    leaves, in_tree = jax.tree.flatten(args)
    entry = self.store.read(self.name)
    if (entry is not None and entry["in_tree"] == in_tree
        and entry["in_avals"] == _avals(leaves)):
      self.hit = True
    else:
      try:
        entry = self._export(leaves, in_tree)
      except Exception as e:  # noqa: BLE001 -- a program jax.export refuses runs as plain jit
        self.not_exported = f"{type(e).__name__}: {str(e)[:300]}"
        warnings.warn(f"trace cache: the {self.name} program could not be exported "
                      f"({self.not_exported}); it is traced and compiled as plain jit, and "
                      "the next run traces it again", stacklevel=3)
        self.store = None
        self._prepare(args)
        return
      self.hit = False
      self.store.write(self.name, entry)
    self._entry = entry
    self._exported = jax.export.deserialize(bytearray(entry["exported"]))

  def _export(self, leaves: list, in_tree: Any) -> dict:
    out: dict[str, Any] = {}

    def flat(*xs):
      ys, out["tree"] = jax.tree.flatten(self.fn(*jax.tree.unflatten(in_tree, xs)))
      return ys

    exported = jax.export.export(jax.jit(flat))(*leaves)
    return {"format": _FORMAT, "exported": bytes(exported.serialize()), "in_tree": in_tree,
            "in_avals": _avals(leaves), "out_tree": out["tree"]}

  def out_info(self, *args) -> Any:
    """The outputs' shapes and dtypes for `args` (a pytree of jax.ShapeDtypeStruct)."""
    self._prepare(args)
    if self.store is None:
      return self._traced.out_info
    return jax.tree.unflatten(self._entry["out_tree"], [
        jax.ShapeDtypeStruct(a.shape, a.dtype, weak_type=a.weak_type)
        for a in self._exported.out_avals])

  def lower(self, *args) -> Any:
    """Traces (or reads) and lowers the program for arguments like `args` (arrays, or
    ShapeDtypeStructs of them); returns jax's `Lowered`, for `compile_lowered`. Tracing
    reads the calling thread's JAX config, so it runs on the caller's thread; the compile
    that follows may run on another (XLA compiles without holding the GIL)."""
    self._prepare(args)
    if self.store is None:
      return self._traced.lower()
    leaves = jax.tree.leaves(args)
    n_donated = len(jax.tree.leaves(args[0])) if self.donate_first else 0
    return jax.jit(self._exported.call, donate_argnums=tuple(range(n_donated))).lower(*leaves)

  def compile_lowered(self, lowered: Any) -> None:
    """Compiles what `lower` returned (the compilation cache's entry where it holds one);
    later calls run it."""
    if self._compiled is None:
      self._compiled = lowered.compile()

  def compile(self, *args) -> None:
    """Compiles the program for arguments like `args` (`lower`, then `compile_lowered`)."""
    if self._compiled is None:
      self.compile_lowered(self.lower(*args))

  def __call__(self, *args) -> Any:
    if self.store is None:   # jit's dispatch: it reuses the program compile() made
      return self.fn(*args)
    self.compile(*args)
    return jax.tree.unflatten(self._entry["out_tree"], self._compiled(*jax.tree.leaves(args)))

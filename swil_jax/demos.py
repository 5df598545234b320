"""Expert demonstrations on disk: the format, a validating loader, selection.

The format (docs/demo_format.md) is a directory, normally `data/<env>/`, holding

- `demos.npz`: flat per-transition arrays, episodes stored one after another,
  observations [N, O] f32, actions [N, A] f32, next_observations [N, O] f32,
  rewards [N] f32, terminations [N] f32 (or bool), truncations [N] f32 (or
  bool), episode_ids [N] int32 (0, 0, ..., 1, 1, ..., E-1);
- `metadata.json`: env, backend, sizes, per-episode returns and lengths, how
  the demos were produced.

Everything here is host-side NumPy: `load_demos` and `select` raise `DemoError`
before anything is traced or compiled. Only `sample_expert` is JAX, and it is
meant to run inside the trainer's scan.
"""
import datetime
import json
import math
import os
import pathlib
from typing import Any, Mapping, NamedTuple, Optional, Union

import jax
import jax.numpy as jnp
import numpy as np

from swil_jax import fileio, replay, types

FORMAT_VERSION = 1
DEMOS_FILE = "demos.npz"
METADATA_FILE = "metadata.json"

# Array fields of demos.npz, in file order.
FIELDS = ("observations", "actions", "next_observations", "rewards",
          "terminations", "truncations", "episode_ids")
_MATRIX_FIELDS = ("observations", "actions", "next_observations")
_FLAG_FIELDS = ("terminations", "truncations")
# Transition attribute -> file field.
_TRANSITION_TO_FIELD = {
    "observation": "observations",
    "action": "actions",
    "next_observation": "next_observations",
    "reward": "rewards",
    "termination": "terminations",
    "truncation": "truncations",
}
# Metadata keys the caller of `save_demos` must give / may give.
_REQUIRED_USER_KEYS = ("env", "backend", "produced_by")
# Metadata keys `save_demos` computes from the arrays.
_COMPUTED_KEYS = ("obs_size", "action_size", "num_episodes", "episode_returns",
                  "episode_lengths", "return_mean", "return_std",
                  "format_version")
# Tolerance between metadata returns and the sums of the stored rewards.
RETURN_RTOL = 1e-5
RETURN_ATOL = 1e-3

PathLike = Union[str, os.PathLike]


class DemoError(ValueError):
  """Demonstrations that are missing, malformed or inconsistent."""


class Demos(NamedTuple):
  """A loaded, validated demonstration set (host NumPy arrays).

  Attributes:
    observations: [N, O] float32 s_t.
    actions: [N, A] float32 a_t.
    next_observations: [N, O] float32 s_{t+1} (true final state at episode ends).
    rewards: [N] float32 env rewards.
    terminations: [N] float32, 1.0 where s_{t+1} is terminal.
    truncations: [N] float32, 1.0 where the episode was cut by a time limit.
    episode_ids: [N] int32, contiguous: episode e occupies one block, ids 0..E-1
      in order.
    metadata: the parsed metadata.json.
  """
  observations: np.ndarray
  actions: np.ndarray
  next_observations: np.ndarray
  rewards: np.ndarray
  terminations: np.ndarray
  truncations: np.ndarray
  episode_ids: np.ndarray
  metadata: dict

  @property
  def num_episodes(self) -> int:
    return int(self.episode_ids[-1]) + 1

  @property
  def episode_lengths(self) -> np.ndarray:
    """[E] int64 transitions per episode."""
    return np.bincount(self.episode_ids, minlength=self.num_episodes)

  @property
  def episode_returns(self) -> np.ndarray:
    """[E] float64 undiscounted return of each episode."""
    return _episode_sums(self.rewards, self.episode_ids, self.num_episodes)


def _err(file: PathLike, field: Optional[str], problem: str) -> DemoError:
  where = f"{file}" if field is None else f"{file}: field '{field}'"
  return DemoError(f"{where}: {problem}")


def _episode_sums(rewards: np.ndarray, episode_ids: np.ndarray,
                  num_episodes: int) -> np.ndarray:
  return np.bincount(episode_ids, weights=rewards.astype(np.float64),
                     minlength=num_episodes)


# ----------------------------------------------------------------------------
# Array validation, shared by save and load.


def validate_arrays(arrays: Mapping[str, np.ndarray], file: PathLike
                     ) -> dict[str, np.ndarray]:
  """Checks dtypes, shapes, values; returns canonical (f32 / int32) copies."""
  out = {}
  for field in FIELDS:
    a = arrays[field]
    kind = a.dtype.kind
    if field == "episode_ids":
      if kind not in "iu":
        raise _err(file, field, f"must be an integer array, got dtype {a.dtype}")
    elif field in _FLAG_FIELDS:
      if not (a.dtype == np.float32 or kind == "b"):
        raise _err(file, field, f"must be float32 or bool, got dtype {a.dtype}")
    elif a.dtype != np.float32:
      raise _err(file, field, f"must be float32, got dtype {a.dtype}")
    want_ndim = 2 if field in _MATRIX_FIELDS else 1
    if a.ndim != want_ndim:
      raise _err(file, field,
                 f"must have {want_ndim} dimensions, got shape {a.shape}")
  n = arrays["observations"].shape[0]
  for field in FIELDS[1:]:
    if arrays[field].shape[0] != n:
      raise _err(file, field,
                 f"has {arrays[field].shape[0]} rows but 'observations' has {n}")
  if n == 0:
    raise _err(file, "episode_ids", "zero transitions (zero episodes)")
  obs_size = arrays["observations"].shape[1]
  if obs_size == 0:
    raise _err(file, "observations", "observation size O is 0")
  if arrays["next_observations"].shape[1] != obs_size:
    raise _err(file, "next_observations",
               f"has O={arrays['next_observations'].shape[1]} but "
               f"'observations' has O={obs_size}")
  if arrays["actions"].shape[1] == 0:
    raise _err(file, "actions", "action size A is 0")
  for field in FIELDS[:-1]:
    a = arrays[field]
    if a.dtype.kind == "f":
      bad = ~np.isfinite(a)
      if bad.any():
        row = int(np.argwhere(bad)[0][0])
        raise _err(file, field, f"contains NaN/inf (first at row {row})")
    out[field] = a.astype(np.float32)
  for field in _FLAG_FIELDS:
    bad = (out[field] != 0.0) & (out[field] != 1.0)
    if bad.any():
      row = int(np.argwhere(bad)[0][0])
      raise _err(file, field,
                 f"must be 0 or 1, got {out[field][row]} at row {row}")
  ids = arrays["episode_ids"]
  if ids[0] != 0:
    raise _err(file, "episode_ids", f"must start at 0, got {ids[0]}")
  steps = np.diff(ids.astype(np.int64))
  bad = (steps != 0) & (steps != 1)
  if bad.any():
    row = int(np.argwhere(bad)[0][0]) + 1
    raise _err(file, "episode_ids",
               f"must be contiguous blocks 0, 0, ..., 1, 1, ..., E-1 (each id "
               f"once, in order); row {row} jumps from {ids[row - 1]} to "
               f"{ids[row]}")
  if int(ids[-1]) > np.iinfo(np.int32).max:
    raise _err(file, "episode_ids", "ids do not fit int32")
  out["episode_ids"] = ids.astype(np.int32)
  # A termination or truncation ends its episode: nothing may follow it.
  last_of_episode = np.append(steps != 0, True)
  for field in _FLAG_FIELDS:
    early = (out[field] == 1.0) & ~last_of_episode
    if early.any():
      row = int(np.argwhere(early)[0][0])
      raise _err(file, field, f"row {row} is flagged but episode {ids[row]} "
                 "continues after it (only an episode's last row may be)")
  return out


def arrays_from_transitions(transitions: Any, episode_ids: Any
                             ) -> dict[str, np.ndarray]:
  """Accepts a Transition, or a mapping keyed by file or Transition names."""
  if hasattr(transitions, "_asdict"):
    transitions = transitions._asdict()
  if not isinstance(transitions, Mapping):
    raise DemoError(
        "transitions must be a Transition or a mapping of arrays, got "
        f"{type(transitions).__name__}")
  arrays = {}
  for key, value in transitions.items():
    field = _TRANSITION_TO_FIELD.get(key, key)
    if field not in FIELDS[:-1]:
      raise DemoError(
          f"transitions: unknown field {key!r}; expected "
          f"{', '.join(FIELDS[:-1])} (or the Transition names)")
    if field in arrays:
      raise DemoError(f"transitions: field {field!r} given twice")
    arrays[field] = value
  missing = [f for f in FIELDS[:-1] if f not in arrays]
  if missing:
    raise DemoError(f"transitions: missing field(s) {', '.join(missing)}")
  arrays["episode_ids"] = episode_ids
  out = {}
  for field, value in arrays.items():
    a = np.asarray(value)
    if field in _FLAG_FIELDS and a.dtype.kind in "iu":
      a = a.astype(np.float32)
    elif a.dtype.kind == "f" and field != "episode_ids":
      a = a.astype(np.float32)
    out[field] = a
  return out


# ----------------------------------------------------------------------------
# Metadata.


def _computed_metadata(arrays: Mapping[str, np.ndarray]) -> dict:
  ids = arrays["episode_ids"]
  num_episodes = int(ids[-1]) + 1
  returns = _episode_sums(arrays["rewards"], ids, num_episodes)
  lengths = np.bincount(ids, minlength=num_episodes)
  return {
      "obs_size": int(arrays["observations"].shape[1]),
      "action_size": int(arrays["actions"].shape[1]),
      "num_episodes": num_episodes,
      "episode_returns": [float(r) for r in returns],
      "episode_lengths": [int(n) for n in lengths],
      "return_mean": float(returns.mean()),
      "return_std": float(returns.std()),
      "format_version": FORMAT_VERSION,
  }


def _check_str(meta: Mapping, key: str, file: PathLike, *, optional=False):
  if key not in meta:
    if optional:
      return
    raise _err(file, key, "missing")
  value = meta[key]
  if optional and value is None:
    return
  if not isinstance(value, str) or not value:
    raise _err(file, key, f"must be a non-empty string, got {value!r}")


def _is_int(x) -> bool:
  return isinstance(x, int) and not isinstance(x, bool)


def _is_number(x) -> bool:
  return (isinstance(x, (int, float)) and not isinstance(x, bool)
          and math.isfinite(x))


def _validate_metadata(meta: Any, arrays: Mapping[str, np.ndarray],
                       file: PathLike) -> None:
  """Checks metadata.json against the (already validated) arrays."""
  if not isinstance(meta, dict):
    raise _err(file, None, f"must hold a JSON object, got {type(meta).__name__}")
  required = (*_REQUIRED_USER_KEYS, "created", *_COMPUTED_KEYS)
  for key in required:
    if key not in meta:
      raise _err(file, key, "missing")
  if meta["format_version"] != FORMAT_VERSION:
    raise _err(file, "format_version",
               f"is {meta['format_version']!r}; this loader reads version "
               f"{FORMAT_VERSION}")
  for key in _REQUIRED_USER_KEYS:
    _check_str(meta, key, file)
  _check_str(meta, "policy_checksum", file, optional=True)
  _check_str(meta, "created", file)
  try:
    datetime.datetime.fromisoformat(meta["created"])
  except ValueError:
    raise _err(file, "created",
               f"is not an ISO 8601 date: {meta['created']!r}") from None
  want = _computed_metadata(arrays)
  for key in ("obs_size", "action_size", "num_episodes"):
    if not _is_int(meta[key]) or meta[key] != want[key]:
      raise _err(file, key, f"is {meta[key]!r} but {DEMOS_FILE} has {want[key]}")
  for key in ("episode_lengths", "episode_returns"):
    value = meta[key]
    if not isinstance(value, list) or len(value) != want["num_episodes"]:
      raise _err(file, key,
                 f"must be a list of {want['num_episodes']} numbers (one per "
                 f"episode), got {value!r:.200}")
    check = _is_int if key == "episode_lengths" else _is_number
    for e, x in enumerate(value):
      if not check(x):
        raise _err(file, key, f"entry {e} is not a valid number: {x!r}")
  if meta["episode_lengths"] != want["episode_lengths"]:
    e = next(e for e, (a, b) in enumerate(
        zip(meta["episode_lengths"], want["episode_lengths"])) if a != b)
    raise _err(file, "episode_lengths",
               f"episode {e} has length {meta['episode_lengths'][e]} but "
               f"{DEMOS_FILE} 'episode_ids' gives {want['episode_lengths'][e]}")
  got = np.asarray(meta["episode_returns"], np.float64)
  ref = np.asarray(want["episode_returns"])
  close = np.isclose(got, ref, rtol=RETURN_RTOL, atol=RETURN_ATOL)
  if not close.all():
    e = int(np.argwhere(~close)[0][0])
    raise _err(file, "episode_returns",
               f"episode {e} return {got[e]} disagrees with the sum of "
               f"{DEMOS_FILE} 'rewards' {ref[e]}")
  for key in ("return_mean", "return_std"):
    if not _is_number(meta[key]) or not np.isclose(
        meta[key], want[key], rtol=RETURN_RTOL, atol=RETURN_ATOL):
      raise _err(file, key,
                 f"is {meta[key]!r} but the stored rewards give {want[key]}")


# ----------------------------------------------------------------------------
# Save.


def _close(given: Any, want: Any) -> bool:
  try:
    given = np.asarray(given, np.float64)
  except (TypeError, ValueError):
    return False
  return given.shape == np.shape(want) and bool(np.allclose(
      given, want, rtol=RETURN_RTOL, atol=RETURN_ATOL))


def save_demos(directory: PathLike, transitions: Any, episode_ids: Any,
               metadata: Mapping[str, Any], *, overwrite: bool = False
               ) -> pathlib.Path:
  """Validates demonstrations and writes them in the swil_jax format.

  Per-episode returns and lengths, `return_mean`, `return_std` (population
  std over episodes), sizes, `num_episodes` and `format_version` are computed
  from the arrays; `created` defaults to now (UTC). Both files are written to
  temporary files and moved into place with `os.replace`, so a reader never
  sees a half-written file.

  Args:
    directory: the demo directory (created if missing), e.g. `data/hopper`.
    transitions: a `types.Transition` of stacked arrays, or a mapping with the
      file names (observations, actions, next_observations, rewards,
      terminations, truncations) or the Transition names (observation, ...).
      Shapes [N, O], [N, A], [N, O], [N], [N], [N]. Floats are stored as
      float32; bool/int flags as float32 0/1.
    episode_ids: [N] integers, contiguous blocks 0..E-1 in order.
    metadata: must hold "env", "backend" and "produced_by" (the command that
      made the demos); may hold "policy_checksum", "created" (ISO 8601) and any
      other JSON-serializable keys. Keys that are computed (see above) may be
      given only if they agree with the arrays.
    overwrite: replace an existing demos.npz / metadata.json.

  Returns:
    The directory path.

  Raises:
    DemoError: invalid arrays or metadata, or files exist and not `overwrite`.
  """
  directory = pathlib.Path(directory)
  npz_path = directory / DEMOS_FILE
  meta_path = directory / METADATA_FILE
  if not overwrite:
    for path in (npz_path, meta_path):
      if path.exists():
        raise DemoError(f"{path} exists; pass overwrite=True to replace it")
  arrays = validate_arrays(arrays_from_transitions(transitions, episode_ids),
                            "transitions")
  if not isinstance(metadata, Mapping):
    raise DemoError(f"metadata must be a mapping, got {type(metadata).__name__}")
  meta = dict(metadata)
  computed = _computed_metadata(arrays)
  for key, value in computed.items():
    if key in meta and meta[key] != value:
      if key in ("episode_returns", "return_mean", "return_std") and _close(
          meta[key], value):
        continue
      raise DemoError(
          f"metadata: field '{key}' is {meta[key]!r:.200} but the arrays give "
          f"{value!r:.200}; leave it out and it is computed")
  meta.update(computed)
  meta.setdefault("created", datetime.datetime.now(datetime.timezone.utc)
                  .replace(microsecond=0).isoformat())
  meta.setdefault("policy_checksum", None)
  _validate_metadata(meta, arrays, "metadata")
  try:
    text = json.dumps(meta, indent=2, allow_nan=False) + "\n"
  except (TypeError, ValueError) as e:
    raise DemoError(f"metadata: not JSON-serializable: {e}") from None
  directory.mkdir(parents=True, exist_ok=True)
  fileio.atomic_write(npz_path, lambda f: np.savez_compressed(f, **arrays))
  fileio.atomic_write(meta_path, text)
  return directory


# ----------------------------------------------------------------------------
# Load.


# How other files begin: a zip (.npz) starts with a local file header "PK\x03\x04" (or an
# empty archive's "PK\x05\x06"), a bare .npy with "\x93NUMPY".
_ZIP_MAGIC = (b"PK\x03\x04", b"PK\x05\x06")
_NPY_MAGIC = b"\x93NUMPY"
_OTHER_MAGIC = ((b"\x89HDF\r\n\x1a\n", "an HDF5 file"), (b"\x1f\x8b", "a gzip file"),
                (b"\x80", "a Python pickle"), (b"BZh", "a bzip2 file"),
                (b"\xfd7zXZ\x00", "an xz file"), (b"(\xb5/\xfd", "a zstd file"))


def read_head(path: pathlib.Path, n: int = 256) -> bytes:
  """The first n bytes of a file (for not_npz_reason)."""
  with open(path, "rb") as f:
    return f.read(n)


def not_npz_reason(head: bytes) -> Optional[str]:
  """None if `head` (the file's first bytes) may begin an .npz or .npy; else what it is."""
  if head.startswith(_ZIP_MAGIC) or head.startswith(_NPY_MAGIC):
    return None
  if not head:
    return "it is empty (0 bytes)"
  for magic, what in _OTHER_MAGIC:
    if head.startswith(magic) and (magic != b"\x80" or head[1:2] in b"\x02\x03\x04\x05"):
      return f"it looks like {what}"
  try:
    text = head.decode("utf-8")
  except UnicodeDecodeError as e:   # a multi-byte character cut at the end is still text
    text = head[:e.start].decode("utf-8") if e.start >= len(head) - 3 else None
  if text and all(c.isprintable() or c in "\t\r\n" for c in text):
    lines = text.splitlines()
    first = lines[0] if lines else text
    kind = ("JSON" if first.lstrip()[:1] in ("{", "[") else
            "a CSV or other text file" if "," in first or "\t" in first else "a text file")
    return f"it looks like {kind}, starting {first[:60]!r}"
  return f"it starts with the bytes {head[:8]!r}"


def _read_npz(path: pathlib.Path) -> dict[str, np.ndarray]:
  try:
    head = read_head(path)
  except OSError as e:
    raise _err(path, None, f"unreadable: {type(e).__name__}: {e}") from None
  what = not_npz_reason(head)
  if what is not None:
    raise DemoError(f"{path} is not a NumPy .npz archive; {what}")
  try:
    npz = np.load(path, allow_pickle=False)
  except Exception as e:  # zipfile, zlib, OSError, ValueError, EOFError...
    raise _err(path, None, f"unreadable or corrupt npz: {type(e).__name__}: {e}"
               ) from None
  if not isinstance(npz, np.lib.npyio.NpzFile):
    raise _err(path, None, "is a bare .npy array, not an .npz archive")
  with npz:
    names = set(npz.files)
    extra = sorted(names - set(FIELDS))
    if extra:
      raise _err(path, extra[0], f"unexpected array(s) {extra}; the format "
                 f"holds exactly {', '.join(FIELDS)}")
    arrays = {}
    for field in FIELDS:
      if field not in names:
        raise _err(path, field, "missing")
      try:
        arrays[field] = npz[field]
      except Exception as e:
        raise _err(path, field, f"unreadable or corrupt: {type(e).__name__}: "
                   f"{e}") from None
  return arrays


def load_demos(directory: PathLike, *, env_name: Optional[str] = None,
               obs_size: Optional[int] = None,
               action_size: Optional[int] = None) -> Demos:
  """Loads and validates a demo directory (pure NumPy, nothing compiled).

  Args:
    directory: holds demos.npz and metadata.json.
    env_name: if given, metadata "env" must equal it.
    obs_size: if given, O of the stored observations must equal it (the env's).
    action_size: if given, A of the stored actions must equal it.

  Returns:
    The validated `Demos` (float32 flags, int32 episode ids).

  Raises:
    DemoError: with the file and field at fault, for missing or unreadable
      files, missing/unexpected arrays or keys, wrong dtypes or shapes, NaN/inf,
      flags not 0/1, non-contiguous episode ids, zero episodes, metadata
      disagreeing with the arrays (sizes, lengths, returns within
      RETURN_RTOL/RETURN_ATOL), or env/size mismatches.
  """
  directory = pathlib.Path(directory)
  if not directory.is_dir():
    raise _err(directory, None, "demo directory does not exist")
  npz_path = directory / DEMOS_FILE
  meta_path = directory / METADATA_FILE
  for path in (npz_path, meta_path):
    if not path.is_file():
      raise _err(path, None, "missing")
  try:
    meta = json.loads(meta_path.read_bytes().decode("utf-8"),
                      parse_constant=_reject_constant)
  except (ValueError, UnicodeDecodeError, OSError) as e:
    raise _err(meta_path, None, f"unreadable or corrupt JSON: {e}") from None
  arrays = validate_arrays(_read_npz(npz_path), npz_path)
  _validate_metadata(meta, arrays, meta_path)
  if env_name is not None and meta["env"] != env_name:
    raise _err(meta_path, "env",
               f"is {meta['env']!r} but demos for {env_name!r} were requested")
  if obs_size is not None and arrays["observations"].shape[1] != obs_size:
    raise _err(npz_path, "observations",
               f"has O={arrays['observations'].shape[1]} but the env "
               f"observation size is {obs_size}")
  if action_size is not None and arrays["actions"].shape[1] != action_size:
    raise _err(npz_path, "actions",
               f"has A={arrays['actions'].shape[1]} but the env action size is "
               f"{action_size}")
  return Demos(**arrays, metadata=meta)


def _reject_constant(name: str):
  raise ValueError(f"non-finite number {name} is not allowed")


# ----------------------------------------------------------------------------
# Selection and sampling.


def _seed_from(key_or_seed: Any) -> np.random.SeedSequence:
  if isinstance(key_or_seed, (int, np.integer)) and not isinstance(
      key_or_seed, bool):
    if key_or_seed < 0:
      raise DemoError(f"seed must be >= 0, got {key_or_seed}")
    return np.random.SeedSequence(int(key_or_seed))
  if isinstance(key_or_seed, jax.Array) and jax.dtypes.issubdtype(
      key_or_seed.dtype, jax.dtypes.prng_key):
    key_or_seed = jax.random.key_data(key_or_seed)
  data = np.asarray(key_or_seed)
  if data.dtype != np.uint32 or data.ndim != 1:
    raise DemoError(
        "key_or_seed must be an int seed or a single JAX PRNG key, got "
        f"{type(key_or_seed).__name__} with dtype {data.dtype}, shape "
        f"{data.shape}")
  return np.random.SeedSequence([int(x) for x in data])


def subsampled_sizes(episode_lengths: Any, subsample: int) -> np.ndarray:
  """Transitions kept per episode by `select`: max(1, T_e // subsample).

  Args:
    episode_lengths: [E] T_e.
    subsample: the factor ς >= 1.

  Returns:
    [E] int64 counts; their sum is the static size of `select`'s arrays.
  """
  lengths = np.asarray(episode_lengths, np.int64)
  return np.maximum(1, lengths // subsample)


def select(demos: Demos, num_trajectories: int, subsample: int,
           key_or_seed: Any) -> types.Transition:
  """Takes the first episodes and subsamples them into fixed-size arrays.

  Episodes 0..num_trajectories-1 are taken (the first ones, in file order:
  deterministic, independent of returns). Episode e of length T_e keeps
  c_e = max(1, T_e // ς) transitions, t = o_e, o_e + ς, ..., o_e + (c_e-1) ς,
  with a random offset o_e drawn uniformly from [0, min(ς, T_e - (c_e-1) ς)),
  i.e. from [0, ς) unless the episode is shorter than ς (then one transition,
  o_e in [0, T_e)). This is GAIL/PWIL's "every ς-th step from a random offset"
  except that the count never depends on the offset (at most the one trailing
  sample an offset < T_e mod ς would add is dropped), so the size
  N_sel = sum_e c_e depends only on the data and ς, not on the seed. Offsets
  are drawn in episode order from `np.random.default_rng(SeedSequence(seed))`.

  Args:
    demos: from `load_demos`.
    num_trajectories: n >= 1, at most the number of stored episodes.
    subsample: ς >= 1 (1 keeps every transition).
    key_or_seed: an int seed >= 0 or a JAX PRNG key (raw uint32 or typed).

  Returns:
    A `Transition` of NumPy float32 arrays: observation [N_sel, O], action
    [N_sel, A], reward, next_observation [N_sel, O], termination, truncation
    [N_sel], in episode/time order.

  Raises:
    DemoError: n < 1, n above the number of episodes, ς < 1, bad key.
  """
  num_episodes = demos.num_episodes
  if not _is_int(num_trajectories) and not isinstance(num_trajectories,
                                                      np.integer):
    raise DemoError(f"num_trajectories must be an int, got {num_trajectories!r}")
  if not _is_int(subsample) and not isinstance(subsample, np.integer):
    raise DemoError(f"subsample must be an int, got {subsample!r}")
  if num_trajectories < 1:
    raise DemoError(f"num_trajectories must be >= 1, got {num_trajectories}")
  if num_trajectories > num_episodes:
    raise DemoError(
        f"asked for {num_trajectories} trajectories but the demos "
        f"({demos.metadata.get('env', '?')}) hold only {num_episodes}")
  if subsample < 1:
    raise DemoError(f"subsample must be >= 1, got {subsample}")
  rng = np.random.default_rng(_seed_from(key_or_seed))
  lengths = demos.episode_lengths
  starts = np.concatenate([[0], np.cumsum(lengths)[:-1]])
  counts = subsampled_sizes(lengths[:num_trajectories], subsample)
  rows = []
  for e in range(num_trajectories):
    high = min(subsample, int(lengths[e] - (counts[e] - 1) * subsample))
    offset = int(rng.integers(0, high))
    rows.append(starts[e] + offset + subsample * np.arange(counts[e]))
  idx = np.concatenate(rows)
  return types.Transition(
      observation=demos.observations[idx],
      action=demos.actions[idx],
      reward=demos.rewards[idx],
      next_observation=demos.next_observations[idx],
      termination=demos.terminations[idx],
      truncation=demos.truncations[idx],
  )


def sample_expert(expert: types.Transition, key: jax.Array,
                  batch_size: int) -> types.Transition:
  """Uniform sampling with replacement from the selected demo transitions.

  Pure and jit/vmap friendly (the size is static from the array shapes).

  Args:
    expert: a `Transition` with leading dim N (from `select`).
    key: PRNG key.
    batch_size: B, static.

  Returns:
    A `Transition` with leading dim B.
  """
  return replay.sample_uniform(expert, key, batch_size, expert.observation.shape[0])


# ----------------------------------------------------------------------------- a run's demos

# Where a run finds `data/<env>/` when its config names no demo directory (SWIL_DATA moves it).
DATA_DIR = pathlib.Path(os.environ.get("SWIL_DATA",
                                       pathlib.Path(__file__).resolve().parent.parent / "data"))


class ExpertData(NamedTuple):
  """The demos a run trains on, on the device (`load_expert`)."""
  transitions: types.Transition  # [N, ...] fixed-size device arrays
  return_mean: Optional[float]   # expert return from the demo metadata
  directory: Optional[str]


class DemoFile(NamedTuple):
  """Demos read and selected before any env is built (see `read_demos`)."""
  demos: Any                     # demos.Demos
  selected: types.Transition     # host arrays of the selected episodes
  directory: str


def read_demos(cfg: Any) -> Optional[DemoFile]:
  """Reads, validates and selects the run's demos; needs no env (so it runs first).

  Raises DemoError for a missing directory, missing/corrupt/truncated files, demos of
  another env, or too few episodes. The obs/action sizes are checked by `load_expert`
  once the env is built. Returns None for SAC without a demo directory.
  """
  directory = cfg.demos or str(DATA_DIR / cfg.env.name)
  if cfg.algo == "sac" and cfg.demos is None and not os.path.isdir(directory):
    return None
  d = load_demos(directory, env_name=cfg.env.name)
  try:
    selected = select(d, cfg.num_demos, cfg.subsample, cfg.seed)
  except DemoError as e:
    raise DemoError(f"{directory} with num_demos={cfg.num_demos}, "
                              f"subsample={cfg.subsample}: {e}") from None
  return DemoFile(d, selected, directory)


def load_expert(cfg: Any, obs_size: int, action_size: int, *,
                demos: Optional[DemoFile] = None) -> ExpertData:
  """Loads (unless `demos` is given) and validates demos against the env's sizes."""
  if demos is None:
    demos = read_demos(cfg)
  if demos is None:
    dummy = types.Transition(observation=np.zeros((1, obs_size), np.float32),
                       action=np.zeros((1, action_size), np.float32),
                       reward=np.zeros((1,), np.float32),
                       next_observation=np.zeros((1, obs_size), np.float32),
                       termination=np.zeros((1,), np.float32),
                       truncation=np.zeros((1,), np.float32))
    return ExpertData(dummy, None, None)
  d = demos.demos
  npz = os.path.join(demos.directory, DEMOS_FILE)
  for field, letter, have, want in (("observations", "O", d.observations.shape[1], obs_size),
                                    ("actions", "A", d.actions.shape[1], action_size)):
    if have != want:
      raise DemoError(f"{npz}: field '{field}' has {letter}={have} but the env "
                                f"{cfg.env.name} ({cfg.env.backend}) has {want}")
  return ExpertData(jax.tree.map(jnp.asarray, demos.selected), float(d.metadata["return_mean"]),
                    demos.directory)

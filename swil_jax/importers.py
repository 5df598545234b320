"""Convert local demonstration files from other projects into our format.

Nothing is downloaded: point the importer at files already on disk. Each
reader returns flat per-transition arrays plus episode ids, which
`convert` hands to `swil_jax.demos.save_demos` (so the result passes the same
validation as our own demos). Problems raise `demos.DemoError` naming the file
and the field (or HDF5 group) at fault.

Layouts read:

- **Minari** (HDF5 storage): `main_data.hdf5` (SRC may be the dataset
  directory, its `data/` directory or the file) with one group per episode,
  `episode_<id>`, each holding `observations` [T+1, O] (initial and final
  state included), `actions` [T, A], `rewards` [T], `terminations` [T],
  `truncations` [T]. Episodes are taken in increasing <id> order and
  renumbered 0..E-1; s_{t+1} = observations[t + 1]. Dict/Tuple observation or
  action spaces (stored as sub-groups) and discrete actions are rejected.
- **D4RL** HDF5: flat `observations` [N, O], `actions` [N, A], `rewards` [N],
  `terminals` [N], `timeouts` [N], optional `next_observations` [N, O]
  (other keys such as `infos/*`, `metadata/*` are ignored). An episode ends at
  each row with `terminals | timeouts`; rows after the last such row form a
  final episode whose last row gets truncation 1 (cut by the end of the
  data). With `next_observations`, every row is kept. Without it, s_{t+1} =
  observations[t + 1] is only known inside an episode, so the last row of
  every episode is dropped (its successor is the next episode's reset state)
  and the new last row is marked truncation 1, termination 0; episodes left
  empty are dropped. The count is recorded in metadata
  `source.dropped_final_transitions`.
- **imitation** (HumanCompatibleAI/imitation `data.serialize.save`): the
  old `.npz` layout (imitation < 1.0, `types.save`) with `obs` [sum(T_i + 1),
  O] (each trajectory's T_i + 1 observations back to back), `acts`
  [sum T_i, A], `rews` [sum T_i], `terminal` [E] bool, `indices` [E - 1] =
  cumsum(T_i)[:-1], `infos` (pickled dicts; never read, so the file is loaded
  with `allow_pickle=False`); or the HuggingFace `datasets` directory written
  by newer versions (one row per trajectory with `obs`, `acts`, `rews`,
  `terminal`; needs the `datasets` package). imitation's `terminal` is True
  for every complete episode, including time-limit ends, so it cannot tell
  termination from truncation: by default a terminal trajectory ends with
  termination 1 and a non-terminal one with truncation 1; with
  `time_limit=T`, terminal trajectories of exactly T transitions end with
  truncation 1 instead. The old pickle layout is refused (unpickling runs
  arbitrary code).

CLI: `python -m swil_jax.importers {minari,d4rl,imitation} SRC OUT_DIR --env NAME
[--backend B] [--obs-size O] [--action-size A] [--time-limit T] [--overwrite]`.
"""
import argparse
import json
import os
import pathlib
import re
import shlex
import sys
from typing import NamedTuple, Optional, Sequence

import numpy as np

from swil_jax import demos
from swil_jax.demos import DemoError

FORMATS = ("minari", "d4rl", "imitation")
_EPISODE_GROUP = re.compile(r"^episode_(\d+)$")


class Converted(NamedTuple):
  """Flat arrays in our field names, ready for `demos.save_demos`.

  Attributes:
    transitions: dict with observations [N, O], actions [N, A],
      next_observations [N, O], rewards [N], terminations [N], truncations [N].
    episode_ids: [N] int32, contiguous 0..E-1.
    source: JSON-serializable description of where the data came from.
  """
  transitions: dict
  episode_ids: np.ndarray
  source: dict


def _err(file, field, problem) -> DemoError:
  where = f"{file}" if field is None else f"{file}: field '{field}'"
  return DemoError(f"{where}: {problem}")


def _h5py():
  try:
    import h5py  # pylint: disable=g-import-not-at-top
  except ImportError:
    raise ImportError(
        "reading Minari / D4RL HDF5 files needs h5py, an optional dependency: "
        "pip install h5py (or pip install 'swil_jax[import]')") from None
  return h5py


def _open_h5(path: pathlib.Path):
  h5py = _h5py()
  if not path.is_file():
    raise _err(path, None, "missing")
  try:
    return h5py.File(path, "r")
  except (OSError, ValueError) as e:
    raise _err(path, None, f"not a readable HDF5 file: {e}") from None


def _read(container, name: str, file, label: str) -> np.ndarray:
  """Reads dataset `name` of an HDF5 group (or a mapping) as an array."""
  if name not in container:
    raise _err(file, label, "missing")
  h5py = sys.modules.get("h5py")
  try:
    node = container[name]
    if h5py is not None and isinstance(node, h5py.Group):
      raise _err(file, label, "is a group (Dict/Tuple space); only flat Box "
                 "spaces are supported")
    if h5py is not None and isinstance(node, h5py.Dataset):
      node = node[()]
    return np.asarray(node)
  except DemoError:
    raise
  except Exception as e:  # corrupt chunks, pickled arrays, bad zip members...
    raise _err(file, label, f"unreadable: {type(e).__name__}: {e}") from None


def _float(a: np.ndarray, file, label, ndim: int) -> np.ndarray:
  if a.dtype.kind != "f":
    raise _err(file, label, f"must be floating point (a continuous Box), got "
               f"dtype {a.dtype}")
  if a.ndim != ndim:
    raise _err(file, label, f"must have {ndim} dimensions, got shape {a.shape}")
  if not np.isfinite(a).all():
    raise _err(file, label, "contains NaN/inf")
  return a


def _per_step(a: np.ndarray, file, label, what: str) -> np.ndarray:
  """[T] (or [T, 1]) numbers or bools as [T]; `what` names them in the error."""
  if a.ndim == 2 and a.shape[1] == 1:
    a = a[:, 0]
  if a.dtype.kind not in "fiub" or a.ndim != 1:
    raise _err(file, label, f"must be [T] {what}, got dtype {a.dtype} shape "
               f"{a.shape}")
  return a


def _rewards(a: np.ndarray, file, label) -> np.ndarray:
  a = _per_step(a, file, label, "numbers").astype(np.float64)
  if not np.isfinite(a).all():
    raise _err(file, label, "contains NaN/inf")
  return a


def _flags(a: np.ndarray, file, label) -> np.ndarray:
  a = _per_step(a, file, label, "flags")
  if not np.isin(a, (0, 1)).all():
    raise _err(file, label, "must hold only 0/1 (or bool)")
  return a.astype(bool)


class _Episode(NamedTuple):
  obs: np.ndarray
  act: np.ndarray
  rew: np.ndarray
  next_obs: np.ndarray
  term: np.ndarray
  trunc: np.ndarray


_EPISODE_NAMES = ("observations", "actions", "rewards", "next_observations",
                  "terminations", "truncations")


def _check_episode(ep: _Episode, file, label) -> None:
  t = ep.act.shape[0]
  for name, a in zip(_EPISODE_NAMES, ep):
    if a.shape[0] != t:
      raise _err(file, f"{label}{name}", f"has {a.shape[0]} rows but the "
                 f"episode has {t} actions")
  for name, a in (("terminations", ep.term), ("truncations", ep.trunc)):
    if a[:-1].any():
      row = int(np.argmax(a[:-1]))
      raise _err(file, f"{label}{name}", f"step {row} of {t} is flagged: the "
                 "episode goes on after its end (split episodes first)")


def _concat(episodes: Sequence[_Episode], file) -> tuple[dict, np.ndarray]:
  if not episodes:
    raise _err(file, None, "holds no (non-empty) episodes")
  sizes = {(ep.obs.shape[1], ep.act.shape[1]) for ep in episodes}
  if len(sizes) != 1:
    raise _err(file, "observations", f"episodes disagree on (O, A): "
               f"{sorted(sizes)}")
  cat = lambda i: np.concatenate([ep[i] for ep in episodes])
  transitions = {
      "observations": cat(0), "actions": cat(1), "rewards": cat(2),
      "next_observations": cat(3), "terminations": cat(4).astype(np.float32),
      "truncations": cat(5).astype(np.float32)}
  ids = np.repeat(np.arange(len(episodes), dtype=np.int32),
                  [len(ep.act) for ep in episodes])
  return transitions, ids


# ----------------------------------------------------------------------------
# Minari.


def _minari_file(src: pathlib.Path) -> pathlib.Path:
  for path in (src, src / "main_data.hdf5", src / "data" / "main_data.hdf5"):
    if path.is_file():
      return path
  raise _err(src, None, "no Minari main_data.hdf5 here (looked at SRC, "
             "SRC/main_data.hdf5 and SRC/data/main_data.hdf5)")


def read_minari(src: os.PathLike) -> Converted:
  """Reads a Minari HDF5 dataset (see the module docstring).

  Args:
    src: the dataset directory, its data/ directory, or main_data.hdf5.

  Returns:
    The flat arrays, episodes in increasing Minari id order.

  Raises:
    DemoError: missing file/groups/datasets, non-Box spaces, wrong shapes,
      NaN/inf, flags inside an episode.
  """
  path = _minari_file(pathlib.Path(src))
  with _open_h5(path) as f:
    groups = {}
    for name in f.keys():
      m = _EPISODE_GROUP.match(name)
      if m:
        groups[int(m.group(1))] = name
    if not groups:
      raise _err(path, "episode_0", "no episode_<id> groups")
    episodes, skipped = [], []
    for eid in sorted(groups):
      g = f[groups[eid]]
      label = f"{groups[eid]}/"
      obs_all = _float(_read(g, "observations", path, label + "observations"),
                       path, label + "observations", 2)
      act = _float(_read(g, "actions", path, label + "actions"), path,
                   label + "actions", 2)
      t = act.shape[0]
      if obs_all.shape[0] != t + 1:
        raise _err(path, label + "observations", f"has {obs_all.shape[0]} rows;"
                   f" Minari stores T + 1 = {t + 1} (initial and final state)")
      if t == 0:
        skipped.append(eid)
        continue
      ep = _Episode(
          obs=obs_all[:-1], act=act,
          rew=_rewards(_read(g, "rewards", path, label + "rewards"), path,
                       label + "rewards"),
          next_obs=obs_all[1:],
          term=_flags(_read(g, "terminations", path, label + "terminations"),
                      path, label + "terminations"),
          trunc=_flags(_read(g, "truncations", path, label + "truncations"),
                       path, label + "truncations"))
      _check_episode(ep, path, label)
      episodes.append(ep)
    source = {"format": "minari", "path": str(path.resolve()),
              "minari_episode_ids": sorted(set(groups) - set(skipped)),
              "skipped_empty_episodes": skipped}
    dataset_id = f.attrs.get("dataset_id")
    if dataset_id is not None:
      source["dataset_id"] = str(
          dataset_id.decode() if isinstance(dataset_id, bytes) else dataset_id)
  transitions, ids = _concat(episodes, path)
  return Converted(transitions, ids, source)


# ----------------------------------------------------------------------------
# D4RL.


def read_d4rl(src: os.PathLike) -> Converted:
  """Reads a D4RL-style flat HDF5 file (see the module docstring).

  Args:
    src: the .hdf5 file.

  Returns:
    The flat arrays, split into episodes at terminals | timeouts.

  Raises:
    DemoError: missing/ill-shaped datasets, NaN/inf, nothing left.
  """
  path = pathlib.Path(src)
  with _open_h5(path) as f:
    obs = _float(_read(f, "observations", path, "observations"), path,
                 "observations", 2)
    act = _float(_read(f, "actions", path, "actions"), path, "actions", 2)
    rew = _rewards(_read(f, "rewards", path, "rewards"), path, "rewards")
    term = _flags(_read(f, "terminals", path, "terminals"), path, "terminals")
    trunc = _flags(_read(f, "timeouts", path, "timeouts"), path, "timeouts")
    has_next = "next_observations" in f
    if has_next:
      nxt = _float(_read(f, "next_observations", path, "next_observations"),
                   path, "next_observations", 2)
  n = obs.shape[0]
  named = {"actions": act, "rewards": rew, "terminals": term,
           "timeouts": trunc}
  if has_next:
    named["next_observations"] = nxt
  for name, a in named.items():
    if a.shape[0] != n:
      raise _err(path, name, f"has {a.shape[0]} rows but 'observations' has {n}")
  if has_next and nxt.shape[1] != obs.shape[1]:
    raise _err(path, "next_observations", f"has O={nxt.shape[1]} but "
               f"'observations' has O={obs.shape[1]}")
  ends = np.flatnonzero(term | trunc)
  bounds = list(zip(np.concatenate([[0], ends[:-1] + 1]).astype(int),
                    (ends + 1).astype(int)))
  trailing = int(ends[-1]) + 1 if len(ends) else 0
  if trailing < n:
    bounds.append((trailing, n))
  episodes, dropped = [], 0
  for lo, hi in bounds:
    e_term, e_trunc = term[lo:hi].copy(), trunc[lo:hi].copy()
    if has_next:
      e_next = nxt[lo:hi]
      if not (e_term[-1] or e_trunc[-1]):
        e_trunc[-1] = True  # cut by the end of the data
    else:
      dropped += 1
      hi -= 1
      if hi == lo:
        continue
      e_next = obs[lo + 1:hi + 1]
      e_term, e_trunc = e_term[:-1], e_trunc[:-1]
      e_trunc[-1] = True
    episodes.append(_Episode(obs[lo:hi], act[lo:hi], rew[lo:hi], e_next,
                             e_term, e_trunc))
  transitions, ids = _concat(episodes, path)
  source = {"format": "d4rl", "path": str(path.resolve()),
            "has_next_observations": has_next,
            "dropped_final_transitions": dropped}
  return Converted(transitions, ids, source)


# ----------------------------------------------------------------------------
# imitation.


def _imitation_trajectories(path: pathlib.Path):
  """Yields (obs [T+1, O], acts [T, A], rews [T], terminal) per trajectory."""
  if path.is_dir():
    yield from _imitation_hf(path)
    return
  if not path.is_file():
    raise _err(path, None, "missing")
  try:
    what = demos.not_npz_reason(demos.read_head(path))
  except OSError as e:
    raise _err(path, None, f"unreadable: {type(e).__name__}: {e}") from None
  if what is not None and "a Python pickle" not in what:
    raise DemoError(f"{path} is not a NumPy .npz archive; {what}")
  try:
    npz = np.load(path, allow_pickle=False)
  except ValueError as e:
    if "pickle" in str(e):
      raise _err(path, None, "is the old pickle layout of imitation "
                 "trajectories, which is refused (unpickling runs arbitrary "
                 "code); re-save it with imitation's serialize.save") from None
    raise _err(path, None, f"unreadable: {e}") from None
  except Exception as e:
    raise _err(path, None, f"unreadable: {type(e).__name__}: {e}") from None
  if not isinstance(npz, np.lib.npyio.NpzFile):
    raise _err(path, None, "is not an .npz archive of imitation trajectories")
  with npz:
    if "rews" not in npz.files and "acts" in npz.files:
      raise _err(path, "rews", "missing: these are Trajectory objects without "
                 "rewards; the demo format needs env rewards")
    arrays = {k: _read(npz, k, path, k)
              for k in ("obs", "acts", "rews", "terminal", "indices")}
  obs = _float(arrays["obs"], path, "obs", 2)
  acts = _float(arrays["acts"], path, "acts", 2)
  rews = _rewards(arrays["rews"], path, "rews")
  terminal = _flags(arrays["terminal"], path, "terminal")
  indices = arrays["indices"]
  num = terminal.shape[0]
  if indices.shape == (0,):  # one trajectory: np.cumsum([]) is float64
    indices = indices.astype(np.int64)
  if indices.dtype.kind not in "iu" or indices.shape != (max(num - 1, 0),):
    raise _err(path, "indices", f"must be [E - 1] = [{num - 1}] integers for "
               f"E = {num} trajectories, got dtype {indices.dtype} shape "
               f"{indices.shape}")
  if num == 0:
    raise _err(path, "terminal", "zero trajectories")
  bounds = np.concatenate([[0], indices.astype(np.int64), [acts.shape[0]]])
  if (np.diff(bounds) < 0).any():
    raise _err(path, "indices", "must be non-decreasing and within 'acts'")
  if rews.shape[0] != acts.shape[0]:
    raise _err(path, "rews", f"has {rews.shape[0]} rows but 'acts' has "
               f"{acts.shape[0]}")
  if obs.shape[0] != acts.shape[0] + num:
    raise _err(path, "obs", f"has {obs.shape[0]} rows; one extra observation "
               f"per trajectory means len(acts) + E = {acts.shape[0] + num}")
  for i in range(num):
    lo, hi = int(bounds[i]), int(bounds[i + 1])
    yield obs[lo + i:hi + i + 1], acts[lo:hi], rews[lo:hi], bool(terminal[i])


def _imitation_hf(path: pathlib.Path):
  """HuggingFace datasets directory written by imitation >= 1.0."""
  try:
    import datasets  # pylint: disable=g-import-not-at-top
  except ImportError:
    raise ImportError(
        f"{path} is a directory, i.e. imitation's HuggingFace datasets layout; "
        "reading it needs the `datasets` package (pip install datasets), or "
        "re-save the trajectories in the old .npz layout") from None
  try:
    ds = datasets.load_from_disk(str(path))
  except Exception as e:
    raise _err(path, None, f"not a readable HuggingFace dataset: {e}") from None
  for key in ("obs", "acts", "rews", "terminal"):
    if key not in ds.column_names:
      raise _err(path, key, "missing column")
  for i in range(len(ds)):
    row = ds[i]
    label = f"row {i} "
    obs = np.asarray(row["obs"])
    acts = np.asarray(row["acts"])
    if obs.dtype == object or acts.dtype == object:
      raise _err(path, label + "obs", "ragged or dict observations are not "
                 "supported")
    yield (_float(obs, path, label + "obs", 2), _float(acts, path,
           label + "acts", 2), _rewards(np.asarray(row["rews"]), path,
           label + "rews"), bool(row["terminal"]))


def read_imitation(src: os.PathLike, *, time_limit: Optional[int] = None
                   ) -> Converted:
  """Reads imitation's saved trajectories (see the module docstring).

  Args:
    src: the .npz file (old layout) or the HuggingFace datasets directory.
    time_limit: if given, terminal trajectories of exactly this many
      transitions are time-limit ends (truncation), not terminations.

  Returns:
    The flat arrays, one episode per trajectory (empty ones skipped).

  Raises:
    DemoError: missing/ill-shaped fields, pickle layout, no rewards.
  """
  path = pathlib.Path(src)
  if time_limit is not None and time_limit < 1:
    raise DemoError(f"time_limit must be >= 1, got {time_limit}")
  episodes, skipped = [], 0
  for i, (obs, acts, rews, terminal) in enumerate(
      _imitation_trajectories(path)):
    t = acts.shape[0]
    if obs.shape[0] != t + 1:
      raise _err(path, "obs", f"trajectory {i} has {obs.shape[0]} "
                 f"observations for {t} actions (want {t + 1})")
    if rews.shape[0] != t:
      raise _err(path, "rews", f"trajectory {i} has {rews.shape[0]} rewards "
                 f"for {t} actions")
    if t == 0:
      skipped += 1
      continue
    term = np.zeros(t, bool)
    trunc = np.zeros(t, bool)
    if terminal and not (time_limit is not None and t == time_limit):
      term[-1] = True
    else:
      trunc[-1] = True
    episodes.append(_Episode(obs[:-1], acts, rews, obs[1:], term, trunc))
  transitions, ids = _concat(episodes, path)
  rule = ("terminal -> termination, else truncation" if time_limit is None else
          f"terminal with {time_limit} steps -> truncation, other terminal -> "
          "termination, non-terminal -> truncation")
  source = {"format": "imitation", "path": str(path.resolve()),
            "termination_rule": rule, "skipped_empty_trajectories": skipped}
  return Converted(transitions, ids, source)


# ----------------------------------------------------------------------------
# Conversion and CLI.


def convert(fmt: str, src: os.PathLike, out_dir: os.PathLike, *, env: str,
            backend: str = "external", obs_size: Optional[int] = None,
            action_size: Optional[int] = None,
            time_limit: Optional[int] = None, overwrite: bool = False,
            produced_by: Optional[str] = None) -> pathlib.Path:
  """Reads `src` in layout `fmt` and writes our format to `out_dir`.

  Args:
    fmt: "minari", "d4rl" or "imitation".
    src: the source file or directory.
    out_dir: the demo directory to write (e.g. data/hopper).
    env: metadata "env" (our env name, e.g. "hopper").
    backend: metadata "backend"; "external" by default (not Brax-generated).
    obs_size: if given, O must equal it (the Brax env's observation size).
    action_size: if given, A must equal it.
    time_limit: imitation only, see `read_imitation`.
    overwrite: replace existing demo files.
    produced_by: metadata "produced_by"; defaults to the equivalent CLI call.

  Returns:
    out_dir.

  Raises:
    DemoError: invalid source data, size mismatch, or existing files.
  """
  if time_limit is not None and fmt != "imitation":
    raise ValueError("time_limit applies to the imitation format only")
  if fmt == "minari":
    converted = read_minari(src)
  elif fmt == "d4rl":
    converted = read_d4rl(src)
  elif fmt == "imitation":
    converted = read_imitation(src, time_limit=time_limit)
  else:
    raise ValueError(f"unknown format {fmt!r}; valid: {', '.join(FORMATS)}")
  t = converted.transitions
  for name, want, got in (("observations", obs_size, t["observations"].shape[1]),
                          ("actions", action_size, t["actions"].shape[1])):
    if want is not None and got != want:
      raise _err(src, name, f"size {got} does not match the env's {want}")
  if produced_by is None:
    args = [fmt, str(src), str(out_dir), "--env", env, "--backend", backend]
    for flag, value in (("--obs-size", obs_size), ("--action-size", action_size),
                        ("--time-limit", time_limit)):
      if value is not None:
        args += [flag, str(value)]
    produced_by = "python -m swil_jax.importers " + shlex.join(args)
  metadata = {"env": env, "backend": backend, "produced_by": produced_by,
              "source": converted.source}
  return demos.save_demos(out_dir, t, converted.episode_ids, metadata,
                          overwrite=overwrite)


def main(argv: Optional[Sequence[str]] = None) -> int:
  """CLI entry point; returns the exit status."""
  parser = argparse.ArgumentParser(
      prog="python -m swil_jax.importers",
      description="Convert local Minari / D4RL / imitation demonstrations into "
      "the swil_jax demo format (docs/demo_format.md).")
  parser.add_argument("format", choices=FORMATS)
  parser.add_argument("src", help="source file or directory")
  parser.add_argument("out_dir", help="demo directory to write, e.g. data/hopper")
  parser.add_argument("--env", required=True, help="env name for the metadata")
  parser.add_argument("--backend", default="external")
  parser.add_argument("--obs-size", type=int)
  parser.add_argument("--action-size", type=int)
  parser.add_argument("--time-limit", type=int,
                      help="imitation: terminal trajectories of this length "
                      "are time-limit truncations")
  parser.add_argument("--overwrite", action="store_true")
  args = parser.parse_args(argv)
  argv = sys.argv[1:] if argv is None else list(argv)
  try:
    out = convert(args.format, args.src, args.out_dir, env=args.env,
                  backend=args.backend, obs_size=args.obs_size,
                  action_size=args.action_size, time_limit=args.time_limit,
                  overwrite=args.overwrite,
                  produced_by="python -m swil_jax.importers " + shlex.join(argv))
  except (ValueError, ImportError) as e:  # DemoError is a ValueError
    print(f"error: {e}", file=sys.stderr)
    return 1
  meta = json.loads((pathlib.Path(out) / demos.METADATA_FILE).read_text())
  print(f"wrote {out}: {meta['num_episodes']} episodes, "
        f"{sum(meta['episode_lengths'])} transitions, return "
        f"{meta['return_mean']:.2f} +/- {meta['return_std']:.2f}")
  return 0


if __name__ == "__main__":
  sys.exit(main())

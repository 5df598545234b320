"""Eval-return curves of run directories, as a PNG.

    python -m swil_jax.plot RUN_DIR [RUN_DIR ...] [--out FILE.png] [--normalized | --raw]
                            [--band minmax|std] [--title TEXT] [--label TEXT ...]

One curve per run directory (written by `python -m swil_jax.train --out RUN_DIR`):
the eval return at each eval interval of `metrics.jsonl`, averaged over the run's
seeds, with a shaded band over seeds. The band is the min-max over seeds by
default (`--band std`: mean +/- one standard deviation over seeds, population
std). The y-axis is the expert-normalized return (`normalized_return_per_seed`,
return / expert return of the demos) when every run has it, else the raw return;
`--normalized` / `--raw` force one. Curve labels come from each run's config.json
(env, backend, algo, number of demos, seeds), followed by every other config key whose
value differs between the runs plotted together (e.g. "reward.scale=0"); runs whose
labels still coincide get their directory name.

matplotlib is an optional dependency (`pip install -e ".[plot]"`); it is imported
only when a plot is drawn, and drawn with the Agg canvas directly, so pyplot's
global backend is never touched. `read_curve` needs only NumPy.
"""
import argparse
import json
import os
import pathlib
import sys
import warnings
from typing import Any, Optional, Sequence, Union

import numpy as np

PathLike = Union[str, os.PathLike]

RAW_KEY = "eval_return_per_seed"
NORMALIZED_KEY = "normalized_return_per_seed"
BANDS = ("minmax", "std")
# Figure size in inches and resolution: the PNG is FIGSIZE * DPI pixels (640 x 400).
FIGSIZE = (6.4, 4.0)
DPI = 100


class RunDirError(ValueError):
  """A run directory is missing, incomplete or malformed."""


def _metrics_path(run_dir: PathLike) -> pathlib.Path:
  run = pathlib.Path(run_dir)
  if not run.is_dir():
    raise RunDirError(f"{run}: no such run directory")
  path = run / "metrics.jsonl"
  if not path.is_file():
    raise RunDirError(f"{path}: missing (the run has not finished a log interval yet, or "
                      f"{run} is not a run directory)")
  return path


def read_metrics(run_dir: PathLike) -> list[dict]:
  """The lines of `run_dir/metrics.jsonl`, in order.

  A cut last line (the run was killed mid-write) is dropped with a warning; a
  malformed line followed by good lines raises.

  Args:
    run_dir: a run directory.

  Returns:
    One dict per log interval.

  Raises:
    RunDirError: missing directory or file, or a malformed line inside the file.
  """
  path = _metrics_path(run_dir)
  raw_lines = [x for x in path.read_text().splitlines() if x.strip()]
  lines = []
  for i, raw in enumerate(raw_lines):
    try:
      line = json.loads(raw)
    except json.JSONDecodeError as e:
      if i == len(raw_lines) - 1:
        warnings.warn(f"{path}: last line {i + 1} is cut ({e}); ignoring it")
        break
      raise RunDirError(f"{path}: line {i + 1} is not JSON ({e})") from None
    if not isinstance(line, dict) or "env_steps" not in line:
      raise RunDirError(f"{path}: line {i + 1} has no 'env_steps'")
    lines.append(line)
  return lines


def read_curve(run_dir: PathLike, *, normalized: bool = False
               ) -> tuple[np.ndarray, np.ndarray]:
  """Eval returns per seed at every eval interval of a run.

  Args:
    run_dir: a run directory.
    normalized: read `normalized_return_per_seed` (return / expert return)
      instead of `eval_return_per_seed` (mean over eval episodes).

  Returns:
    (steps [T] int64 env steps, returns [T, S] float64), T eval intervals, S seeds.

  Raises:
    RunDirError: missing/malformed metrics, no eval interval with the requested
      key, a line whose seed count differs from the others, or env steps that do
      not increase.
  """
  key = NORMALIZED_KEY if normalized else RAW_KEY
  lines = read_metrics(run_dir)
  path = _metrics_path(run_dir)
  evals = [(i, x) for i, x in enumerate(lines) if key in x]
  if not evals:
    hint = (" (runs without demos, e.g. --algo sac without data/<env>, have no normalized "
            "return; plot with --raw)" if normalized else "")
    raise RunDirError(f"{path}: no line has {key!r}: no eval interval finished yet{hint}")
  steps = np.array([x["env_steps"] for _, x in evals], np.int64)
  rows = [np.asarray(x[key], np.float64).reshape(-1) for _, x in evals]
  num_seeds = rows[0].shape[0]
  for (i, _), row in zip(evals, rows):
    if row.shape[0] != num_seeds:
      raise RunDirError(f"{path}: line {i + 1} has {row.shape[0]} seeds in {key!r}, "
                        f"earlier lines have {num_seeds}")
  if np.any(np.diff(steps) <= 0):
    raise RunDirError(f"{path}: env_steps do not increase: {steps.tolist()}")
  return steps, np.stack(rows)


def has_normalized(run_dir: PathLike) -> bool:
  """Whether any eval line of the run has a normalized return."""
  return any(NORMALIZED_KEY in x for x in read_metrics(run_dir))


def read_config(run_dir: PathLike) -> dict:
  """`run_dir/config.json` as a dict ({"config": {...}, "seeds": S, ...}).

  Raises:
    RunDirError: missing or malformed file.
  """
  path = pathlib.Path(run_dir) / "config.json"
  if not path.is_file():
    raise RunDirError(f"{path}: missing ({run_dir} is not a run directory)")
  try:
    record = json.loads(path.read_text())
  except json.JSONDecodeError as e:
    raise RunDirError(f"{path}: not JSON ({e})") from None
  if not isinstance(record, dict) or not isinstance(record.get("config"), dict):
    raise RunDirError(f"{path}: has no 'config' mapping")
  return record


def run_label(run_dir: PathLike) -> str:
  """A curve label from the run's config, e.g. "hopper/mjx swil, 1 demo, 5 seeds"."""
  record = read_config(run_dir)
  cfg = record["config"]
  env = cfg.get("env", {})
  parts = [f"{env.get('name', '?')}/{env.get('backend', '?')} {cfg.get('algo', '?')}"]
  if cfg.get("algo") != "sac":   # plain SAC learns from the env reward, not from demos
    n = cfg.get("num_demos")
    parts.append(f"{n} demo{'s' if n != 1 else ''}")
    if cfg.get("subsample", 1) != 1:
      parts.append(f"subsample {cfg['subsample']}")
  seeds = record.get("seeds")
  if seeds is not None:
    parts.append(f"{seeds} seed{'s' if seeds != 1 else ''}")
  return ", ".join(parts)


# Config keys that run_label already shows (num_demos and subsample only for algos with demos).
_LABEL_KEYS = ("env.name", "env.backend", "algo")
_DEMO_LABEL_KEYS = ("num_demos", "subsample")
MAX_LABEL_KEYS = 4   # differing keys named in a label; the rest are counted
_ABSENT = object()


def flat_config(config: dict, prefix: str = "") -> dict:
  """A nested config mapping with dotted keys: {"reward": {"scale": 1}} -> {"reward.scale": 1}."""
  flat = {}
  for k, v in config.items():
    if isinstance(v, dict) and v:
      flat.update(flat_config(v, f"{prefix}{k}."))
    else:
      flat[prefix + k] = v
  return flat


def differing_keys(run_dirs: Sequence[PathLike]) -> list[str]:
  """The dotted config keys whose values (or presence) differ between the runs, sorted."""
  return _differing([flat_config(read_config(r)["config"]) for r in run_dirs])


def _differing(flats: Sequence[dict]) -> list[str]:
  keys = sorted(set().union(*flats)) if flats else []
  return [k for k in keys
          if len({json.dumps(f[k], sort_keys=True) if k in f else None for f in flats}) > 1]


def _value_text(v: Any) -> str:
  if v is _ABSENT:
    return "(absent)"
  if isinstance(v, float):
    return f"{v:g}"
  if isinstance(v, str):
    return v
  return json.dumps(v)


def run_labels(run_dirs: Sequence[PathLike]) -> list[str]:
  """One curve label per run: `run_label`, then the config keys that differ between the runs.

  E.g. two SWIL runs that differ only in reward.scale: "hopper/mjx swil, 1 demo, 2 seeds,
  reward.scale=0" and "..., reward.scale=1". Keys `run_label` already shows are not
  repeated; past MAX_LABEL_KEYS keys, the rest are counted ("+3 more keys"). Labels that
  still coincide (nothing differs) get the run directory's name, "... [run_b]".
  """
  run_dirs = list(run_dirs)
  labels = [run_label(r) for r in run_dirs]
  if len(run_dirs) > 1:
    configs = [read_config(r)["config"] for r in run_dirs]
    shown = set(_LABEL_KEYS)
    if all(c.get("algo") != "sac" for c in configs):
      shown.update(_DEMO_LABEL_KEYS)
    flats = [flat_config(c) for c in configs]
    keys = [k for k in _differing(flats) if k not in shown]
    named, more = keys[:MAX_LABEL_KEYS], len(keys) - MAX_LABEL_KEYS
    for i, flat in enumerate(flats):
      parts = [f"{k}={_value_text(flat.get(k, _ABSENT))}" for k in named]
      if more > 0:
        parts.append(f"+{more} more key{'s' if more != 1 else ''}")
      if parts:
        labels[i] = ", ".join([labels[i]] + parts)
  return [f"{lab} [{pathlib.Path(r).name}]" if labels.count(lab) > 1 else lab
          for lab, r in zip(labels, run_dirs)]


def seed_band(returns: np.ndarray, band: str) -> tuple[np.ndarray, np.ndarray]:
  """(low, high) across seeds of returns [T, S] at each eval: min/max or mean +- std (band)."""
  mean = returns.mean(axis=1)
  if band == "minmax":
    return returns.min(axis=1), returns.max(axis=1)
  std = returns.std(axis=1)
  return mean - std, mean + std


def _agg_figure():
  try:
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure
  except ImportError:
    raise ImportError("swil_jax.plot needs matplotlib, an optional dependency: "
                      "pip install matplotlib  (or pip install -e \".[plot]\")") from None
  fig = Figure(figsize=FIGSIZE, dpi=DPI)
  FigureCanvasAgg(fig)
  return fig


# Legend text of the arms of config.ARMS (other arms show their name, e.g. "x0.5").
ARM_LABELS = {"swil": "SWIL", "zero": "reward zeroed", "flipped": "sign-flipped",
              "sac": "SAC on the env reward"}


def run_arms(run_dir: PathLike) -> list[tuple[str, slice]]:
  """The arms of a run with reward factors (`--controls`, train(reward_factors=...)):
  (arm name, its rows of the per-seed lists: run a * seeds + j is arm a, seed j); [] for a
  run without arms."""
  from swil_jax import config as config_lib   # pure Python: no jax
  record = read_config(run_dir)
  names = config_lib.arm_names(record.get("reward_factors"), record.get("env_reward_factors"))
  s = record.get("seeds", 1)
  return [(n, slice(a * s, (a + 1) * s)) for a, n in enumerate(names)]


def plot_runs(run_dirs: Sequence[PathLike], out_path: PathLike, *,
              normalized: Optional[bool] = None, title: Optional[str] = None,
              labels: Optional[Sequence[str]] = None, band: str = "minmax"
              ) -> pathlib.Path:
  """Draws eval return against env steps, one curve per run, into a PNG.

  A run with arms (`run_arms`: SWIL and its controls in one program) draws one curve per
  arm, labelled "<run label>: <arm>". Each curve is the mean over seeds; the shaded band is the min-max over seeds
  (`band="minmax"`) or mean +/- std over seeds (`band="std"`).

  Args:
    run_dirs: run directories (at least one).
    out_path: the PNG to write (parent directories are created); 640 x 400 px.
    normalized: True: expert-normalized returns (every run must have them);
      False: raw returns; None: normalized if every run has them, else raw.
    title: figure title; default none.
    labels: one legend label per run; default from the runs' config.json files
      (`run_labels`: what each run is, then the config keys that differ between the
      runs, then the directory name where two labels would still coincide).
    band: "minmax" or "std".

  Returns:
    The path of the written PNG.

  Raises:
    RunDirError: a run directory is missing, incomplete or lacks the returns asked for.
    ValueError: no run dirs, wrong number of labels, unknown band.
    ImportError: matplotlib is not installed.
  """
  run_dirs = list(run_dirs)
  if not run_dirs:
    raise ValueError("plot_runs: give at least one run directory")
  if band not in BANDS:
    raise ValueError(f"plot_runs: unknown band {band!r}; valid: {', '.join(BANDS)}")
  out = pathlib.Path(out_path)
  if out.suffix.lower() != ".png":
    raise ValueError(f"plot_runs: out_path must end in .png, got {out}")
  if labels is not None and len(labels) != len(run_dirs):
    raise ValueError(f"plot_runs: {len(labels)} labels for {len(run_dirs)} run directories")
  if normalized is None:
    normalized = all(has_normalized(r) for r in run_dirs)
  curves = [read_curve(r, normalized=normalized) for r in run_dirs]
  if labels is None:
    labels = run_labels(run_dirs)

  curves, labels = split_by_arm(run_dirs, curves, labels)
  fig = _agg_figure()
  ax = fig.add_subplot(1, 1, 1)
  for (steps, returns), label in zip(curves, labels):
    lo, hi = seed_band(returns, band)
    (line,) = ax.plot(steps, returns.mean(axis=1), marker="o", markersize=3, label=label)
    if returns.shape[1] > 1:
      ax.fill_between(steps, lo, hi, color=line.get_color(), alpha=0.2, linewidth=0)
  if normalized:
    ax.axhline(1.0, color="grey", linestyle="--", linewidth=1, label="expert")
  ax.set_xlabel("env steps")
  what = "normalized return (expert = 1)" if normalized else "eval return"
  spread = "min-max" if band == "minmax" else "\u00b1 std"
  ax.set_ylabel(f"{what}\nmean over seeds, band: {spread}")
  if title:
    ax.set_title(title)
  ax.grid(True, alpha=0.3)
  ax.legend(fontsize="small")
  fig.tight_layout()
  out.parent.mkdir(parents=True, exist_ok=True)
  fig.savefig(out, format="png", dpi=DPI)
  return out


def split_by_arm(run_dirs, curves, labels):
  """One (curve, label) per arm of each run (a run without arms stays one curve)."""
  out_curves, out_labels = [], []
  for run, (steps, returns), label in zip(run_dirs, curves, labels):
    arms = run_arms(run)
    if arms and arms[-1][1].stop != returns.shape[1]:
      raise RunDirError(f"{run}: config.json names {len(arms)} arms of "
                        f"{arms[0][1].stop} seeds, its metrics have {returns.shape[1]} runs")
    for name, rows in arms or [(None, slice(None))]:
      out_curves.append((steps, returns[:, rows]))
      out_labels.append(label if name is None else f"{label}: {ARM_LABELS.get(name, name)}")
  return out_curves, out_labels


def build_parser() -> argparse.ArgumentParser:
  p = argparse.ArgumentParser(
      prog="python -m swil_jax.plot",
      description="Plot eval return (mean over seeds, band over seeds) against env steps, "
                  "one curve per run directory.")
  p.add_argument("run_dirs", nargs="+", metavar="RUN_DIR")
  p.add_argument("--out", default=None,
                 help="PNG to write (default: RUN_DIR/eval_return.png of the first run)")
  group = p.add_mutually_exclusive_group()
  group.add_argument("--normalized", dest="normalized", action="store_const", const=True,
                     default=None, help="expert-normalized returns (default when every run "
                                        "has them)")
  group.add_argument("--raw", dest="normalized", action="store_const", const=False,
                     help="raw eval returns")
  p.add_argument("--band", choices=BANDS, default="minmax",
                 help="band over seeds: min-max (default) or mean +/- std")
  p.add_argument("--title", default=None)
  p.add_argument("--label", action="append", default=None, metavar="TEXT",
                 help="a run directory's legend label, once per RUN_DIR in their order "
                      "(default: from the runs' config.json); a run with arms adds each "
                      "arm's name to it")
  return p


def main(argv: Optional[Sequence[str]] = None) -> int:
  parser = build_parser()
  ns = parser.parse_args(argv)
  out = ns.out or str(pathlib.Path(ns.run_dirs[0]) / "eval_return.png")
  try:
    path = plot_runs(ns.run_dirs, out, normalized=ns.normalized, title=ns.title, band=ns.band,
                     labels=ns.label)
  except (RunDirError, ValueError, ImportError) as e:
    parser.exit(2, f"error: {e}\n")
  print(path)
  return 0


if __name__ == "__main__":
  sys.exit(main())

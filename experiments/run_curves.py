"""The curves of run directories as one JSON: finished runs and runs a time limit cut alike.

  python experiments/run_curves.py RUN_DIR [RUN_DIR ...] --out FILE.json [--last 5]

Per run directory (`python -m swil_jax.train --out RUN_DIR`, an imitation_check run, or a
`stopped/` copy of one: config.json and metrics.jsonl are enough), per arm where the run
holds several (`plot.run_arms`): at each evaluation the env steps, the normalized return
per seed (eval return / the demos' return) and its mean, and from the same metrics line the
training episode length per seed, the mean SAC batch reward, alpha and the wall seconds;
then the mean over the last `--last` evaluations per seed and over seeds (a steadier read
than one evaluation where evaluations swing), the last env step reached, whether the run
finished (summary.json present), and the chunks' seconds. Reads with `swil_jax.plot`'s
readers (a cut last line is dropped with a warning).
"""
import argparse
import json
import sys
from pathlib import Path
from typing import Optional, Sequence

import numpy as np

from swil_jax import fileio, plot

# Per-seed training metrics copied next to each evaluation (key in metrics.jsonl -> name).
TRAIN_KEYS = {"train_episode_length_per_seed": "train_episode_length",
              "reward_mean_per_seed": "reward_mean", "alpha_per_seed": "alpha"}


def _r(x, nd: int = 3):
  return [round(float(v), nd) for v in x]


def arm_curves(lines: list[dict], arm: slice, last: int) -> dict:
  """The evaluations of one arm (its seeds: `arm`, a slice of the per-seed axis)."""
  evals = []
  for m in lines:
    if plot.NORMALIZED_KEY not in m:
      continue
    norm = np.asarray(m[plot.NORMALIZED_KEY], float)[arm]
    row = {"env_steps": m["env_steps"], "normalized_per_seed": _r(norm),
           "normalized_mean": round(float(norm.mean()), 3)}
    for key, name in TRAIN_KEYS.items():
      if key in m:
        row[name] = _r(np.asarray(m[key], float)[arm], 4)
    if "wall_seconds" in m:
      row["wall_seconds"] = round(m["wall_seconds"], 1)
    evals.append(row)
  out = {"evaluations": evals}
  if evals:
    tail = np.asarray([e["normalized_per_seed"] for e in evals[-last:]])
    out["last_evals"] = {"n": len(tail), "env_steps": [e["env_steps"] for e in evals[-last:]],
                         "mean_per_seed": _r(tail.mean(axis=0)),
                         "mean": round(float(tail.mean()), 3)}
  return out


def run_curves(run_dir: Path, last: int) -> dict:
  """One run directory's record: its config's main fields, its arms' curves, how far it got."""
  lines = plot.read_metrics(run_dir)
  stored = plot.read_config(run_dir)
  cfg = stored.get("config", stored)
  out = {"run": run_dir.name, "env": cfg["env"]["name"], "seeds": stored.get("seeds"),
         "device": stored.get("device"), "num_envs": cfg.get("num_envs"),
         "buffer_size": cfg.get("buffer_size"), "total_steps": cfg.get("total_steps"),
         "reward": cfg.get("reward"), "disc": cfg.get("disc"),
         "env_steps_reached": lines[-1]["env_steps"] if lines else 0,
         "finished": (run_dir / "summary.json").exists(),
         "chunk_seconds": round(sum(m.get("chunk_seconds", 0.0) for m in lines), 1)}
  arms = plot.run_arms(run_dir)
  width = next((len(m[plot.NORMALIZED_KEY]) for m in lines if plot.NORMALIZED_KEY in m), None)
  if not arms or (width is not None and width != len(arms) * stored.get("seeds", 1)):
    # no arms, or one arm's copy of an arms program (imitation_check keeps each arm's
    # lines apart under the program's config.json): its lists are this run's seeds
    arms = [(cfg.get("algo", "run"), slice(None))]
  out["arms"] = {name: arm_curves(lines, arm, last) for name, arm in arms}
  return out


def main(argv: Optional[Sequence[str]] = None) -> None:
  p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
  p.add_argument("runs", nargs="+", help="run directories")
  p.add_argument("--out", required=True, help="the JSON to write")
  p.add_argument("--last", type=int, default=5, help="evaluations in the tail mean")
  a = p.parse_args(argv)
  if a.last < 1:
    p.error(f"--last must be >= 1, got {a.last}")
  runs = []
  for r in a.runs:
    try:
      runs.append(run_curves(Path(r), a.last))
    except plot.RunDirError as e:
      p.error(str(e))
  command = " ".join(["python experiments/run_curves.py", *(argv or sys.argv[1:])])
  fileio.atomic_write(Path(a.out), json.dumps({"command": command, "runs": runs}, indent=1))
  for r in runs:
    for arm, c in r["arms"].items():
      tail = c.get("last_evals", {})
      print(f"{r['run']} [{arm}]: reached {r['env_steps_reached']} env steps"
            f"{'' if r['finished'] else ' (cut)'}; last {tail.get('n')} evals: per seed "
            f"{tail.get('mean_per_seed')}, mean {tail.get('mean')}")
  print(f"wrote {a.out}")


if __name__ == "__main__":
  main()

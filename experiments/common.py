"""The shared code of the scripts in experiments/: a script imports this module and swil_jax,
never another script.

Cells (table1.py, sparsity.py, ablation.py, imitation_check.py). A *cell* is one trained
configuration (env, algo, demos, ...) with S seeds vmapped in one program. Its result is one
JSON file in the results directory, plus a minimal run directory (config.json +
metrics.jsonl) under `<results>/runs/<name>/` that the plot module can draw. A cell whose
JSON exists is skipped, so a script resumes across GPU calls and sessions. A script is what
picks its cells and how it renders them: its own flags, then `add_cell_flags` (seeds, steps,
preset, results, work, time budget, --render-only), and `run_cells(args, cells, render)`.

The imitation check's configurations (imitation_check.py runs them; profile_step.py and
bench_sac_schedule.py time `check_config`): FACTORS, VARIANTS, the arms, the per-env budget
ENV_STEPS, `variant_config`, `check_config`.

Timing (bench_sac_schedule.py, profile_step.py): `wall_seconds`, and a program's matmuls
read from its jaxpr and run alone (`jaxpr_dots`, `dot_flops`, `dots_alone_program`).

Brax's own trainers (train_expert.py, bench_sac_vs_brax.py): `PPOPreset`, `SACPreset` and
`train_expert`, which trains one expert and writes its policy, curve and record.

Then the behaviour of final policies and of demos, and statistics over seeds.
"""
import argparse
import contextlib
import dataclasses
import datetime
import json
import math
import os
import pathlib
import platform
import re
import shutil
import subprocess
import sys
import time
from pathlib import Path
from typing import Any, Callable, Iterable, Optional, Union

import jax
import jax.numpy as jnp
import numpy as np

from swil_jax import brax_compat, config, fileio, presets, runlog, train
from swil_jax.config import TrainConfig

# The paper's Table 1 (1 demonstration, normalized by the expert), docs/references.md.
PAPER_NORMALIZED = {"ant": 0.84, "halfcheetah": 0.84, "hopper": 0.99, "humanoid": 0.95,
                    "walker2d": 0.97}
# The MuJoCo locomotion envs (the paper's): those with an env preset (swil_jax/presets.py).
ENVS = tuple(presets.ENV_PRESETS)
# The imitation algorithms of the algorithm table (swil_jax/config.py's ALGORITHMS), SWIL
# first; "sac" learns from the env's own reward. BASELINES: the paper's baselines, the rest.
IMITATION_ALGOS = ("swil", *(a for a in config.ALGORITHMS if a not in ("swil", "sac")))
BASELINES = IMITATION_ALGOS[1:]


def _git(*args: str) -> Optional[str]:
  try:
    return subprocess.run(["git", *args], capture_output=True, text=True, timeout=10,
                          cwd=Path(__file__).resolve().parent).stdout
  except (OSError, subprocess.SubprocessError):
    return None


def git_commit() -> Optional[str]:
  """The commit of the code that runs: $SWIL_COMMIT when set (a copy of the tree whose .git
  is not the tree's own, e.g. a device that keeps an older .git: gpu_session.sh's caller
  passes the commit it carried), else `git rev-parse HEAD`."""
  return os.environ.get("SWIL_COMMIT") or (_git("rev-parse", "HEAD") or "").strip() or None


def provenance() -> dict:
  """Where a result comes from: device, platform, Python and jax versions, commit (and
  whether the tracked files equal it: git's view, false on a tree newer than its .git),
  command."""
  status = _git("status", "--porcelain", "--untracked-files=no")
  return {"device": jax.devices()[0].device_kind, "platform": jax.devices()[0].platform,
          "versions": {"python": platform.python_version(), "jax": jax.__version__},
          "commit": git_commit(), "tree_clean": None if status is None else not status.strip(),
          "command": " ".join(sys.argv)}


def base_config(env: str, *, preset: Optional[str] = None, **overrides: Any) -> TrainConfig:
  """The CLI's config of `--env ENV [--preset NAME]` plus keyword overrides (nested dicts):
  `presets.resolve`, the one resolution of the CLI and train()."""
  return presets.resolve(env=env, preset=preset, overrides=overrides)


def result_path(results: Path, name: str) -> Path:
  return results / f"{name}.json"


def cell_record(name: str, cfg: TrainConfig, *, seeds: int, summary: dict,
                eval_returns: np.ndarray, normalized: Optional[np.ndarray],
                metrics: list[dict], wall: float) -> dict:
  """A cell's result record: final returns [seeds, episodes] and normalized [seeds], the
  eval curve of `metrics` (metrics.jsonl lines), timings of `summary`, config, provenance."""
  returns = eval_returns.mean(axis=1)
  return {
      "name": name, "env": cfg.env.name, "algo": cfg.algo, "num_demos": cfg.num_demos,
      "subsample": cfg.subsample, "seeds": seeds, "env_steps": summary["env_steps"],
      "return_mean": float(returns.mean()), "return_std": float(returns.std()),
      "return_per_seed": returns.tolist(),
      "expert_return": summary["expert_return"],
      "normalized_mean": float(normalized.mean()) if normalized is not None else None,
      "normalized_std": float(normalized.std()) if normalized is not None else None,
      "normalized_per_seed": normalized.tolist() if normalized is not None else None,
      "paper_normalized": PAPER_NORMALIZED.get(cfg.env.name) if cfg.algo == "swil" else None,
      "wall_seconds": wall, "init_seconds": summary["init_seconds"],
      "chunk_compile_seconds": summary["chunk_compile_seconds"],
      "train_seconds": summary["train_seconds"],
      "curve": [{"env_steps": m["env_steps"], "eval_return_per_seed": m["eval_return_per_seed"],
                 "normalized_per_seed": m.get("normalized_return_per_seed"),
                 "reward_mean": m.get("reward_mean"), "disc_loss": m.get("disc_loss")}
                for m in metrics if "eval_return_per_seed" in m],
      "config": dataclasses.asdict(cfg), **provenance(),
      "finished": time.strftime("%Y-%m-%dT%H:%M:%S"),
  }


def run_cell(name: str, cfg: TrainConfig, *, seeds: int, results: Path,
             work: Path, extra: Optional[dict] = None) -> Optional[dict]:
  """Trains one cell unless its JSON exists; returns the result record."""
  out = result_path(results, name)
  if out.exists():
    print(f"[skip] {name}: {out} exists", flush=True)
    return json.loads(out.read_text())
  run_dir = work / name
  resume = (run_dir / "config.json").exists()
  print(f"[run] {name} seeds={seeds} resume={resume}", flush=True)
  t0 = time.time()
  result = train.train(cfg, seeds=seeds, out_dir=str(run_dir), resume=resume, progress=True)
  wall = time.time() - t0
  summary = json.loads((run_dir / "summary.json").read_text())
  record = cell_record(name, cfg, seeds=seeds, summary=summary,
                       eval_returns=result.eval_returns, normalized=result.normalized_return,
                       metrics=result.metrics, wall=wall)
  record.update(extra or {})
  results.mkdir(parents=True, exist_ok=True)
  keep = results / "runs" / name
  keep.mkdir(parents=True, exist_ok=True)
  for f in ("config.json", "metrics.jsonl", "summary.json"):
    shutil.copy(run_dir / f, keep / f)
  fileio.atomic_write(out, json.dumps(record, indent=2))
  print(f"[done] {name}: return {record['return_mean']:.1f} +/- {record['return_std']:.1f}, "
        f"normalized {record['normalized_mean']}, {wall:.0f}s", flush=True)
  return record


def write_benchmark(results: str | Path, stem: str, out: dict, *, hide: tuple = ("config",)
                    ) -> Path:
  """A benchmark's JSON: `out` with `provenance()` added, printed (less the `hide` keys) and
  written to <results>/<stem>_<platform>.json."""
  out = {**out, **provenance()}
  print(json.dumps({k: v for k, v in out.items() if k not in hide}, indent=1))
  path = Path(results) / f"{stem}_{jax.devices()[0].platform}.json"
  path.parent.mkdir(parents=True, exist_ok=True)
  fileio.atomic_write(path, json.dumps(out, indent=2))
  print(f"wrote {path}")
  return path


def add_cell_flags(p: argparse.ArgumentParser, *, results: str, work: str) -> None:
  """The flags of every cell script: `run_cells` reads them."""
  p.add_argument("--seeds", type=int, default=5)
  p.add_argument("--steps", type=int, default=1_000_000)
  p.add_argument("--preset", default=None,
                 help="extra named preset of swil_jax.presets.PRESETS, e.g. fast (GPU) or cpu")
  p.add_argument("--results", default=results)
  p.add_argument("--work", default=work)
  p.add_argument("--max-seconds", type=float, default=None,
                 help="start no new cell after this many seconds")
  p.add_argument("--render-only", action="store_true")


def run_cells(args: argparse.Namespace, cells: Iterable[tuple[str, TrainConfig]],
              render: Callable[[Path], str]) -> None:
  """Trains each (name, config) of `cells` in turn (`run_cell`), then prints `render`.

  Nothing is trained with --render-only, and no new cell is started after --max-seconds
  (`cells` may be a generator: a cell's config is built only when its turn comes).
  `render(results)` runs when the results directory exists.
  """
  results, t0 = Path(args.results), time.time()
  if not args.render_only:
    for name, cfg in cells:
      if args.max_seconds is not None and time.time() - t0 > args.max_seconds:
        print("[stop] time budget reached", flush=True)
        break
      run_cell(name, cfg, seeds=args.seeds, results=results, work=Path(args.work))
  if results.exists():
    print(render(results))


def load_results(results: Path) -> list[dict]:
  return [json.loads(p.read_text()) for p in sorted(results.glob("*.json"))]


def fmt(mean: Optional[float], std: Optional[float], digits: int = 1) -> str:
  if mean is None:
    return "-"
  return f"{mean:.{digits}f} ± {std:.{digits}f}"


def plot_cells(results: Path, names: list[str], out_png: Path, title: str) -> Optional[Path]:
  from swil_jax import plot
  dirs = [results / "runs" / n for n in names if (results / "runs" / n / "metrics.jsonl").exists()]
  if not dirs:
    return None
  return plot.plot_runs([str(d) for d in dirs], str(out_png), title=title)


# ----------------------------------------------------------------------------- the check

# The single factors of the ablation, each one change to a SWIL configuration.
FACTORS = {
    "relabel": {"reward": {"relabel": True}},
    "nearest": {"reward": {"rule": "nearest"}},
    "unbounded": {"disc": {"bounded": False}},
    "expert-label-1": {"disc": {"expert_label": 1}},
    "max-sw": {"disc": {"loss": "max_sw"}},
    "alpha-lr-3e-4": {"sac": {"alpha_lr": 3e-4}},
    # A fixed temperature at about where SWIL's tuned alpha settles on halfcheetah (0.001-0.005
    # by 40k env steps), from the first update: does the tuned alpha's fall delay learning?
    "fixed-alpha-0.002": {"sac": {"learn_alpha": False, "init_alpha": 0.002}},
    "fixed-alpha-0.01": {"sac": {"learn_alpha": False, "init_alpha": 0.01}},
    "no-policy-delay": {"sac": {"policy_delay": 1}},
    # Brax's SAC's actor std (softplus(raw) + 0.001: 0.69 for a fresh actor, ours 0.22) and
    # its prefill by the initial policy: wider early exploration, for every arm's learner
    "softplus-std": {"sac": {"policy_std": "softplus"}},
    "policy-prefill": {"prefill_actions": "policy"},
    "absorbing": {"reward": {"absorbing": True}},
    "standardize": {"reward": {"standardize": True}},
    "10-slices": {"disc": {"num_slices": 10}},
    # A regularized projection net (GAIL-SN's and DAC's remedies for a discriminator that
    # separates the two measures: with one bounded slice, sw2_atoms near its maximum 4 means
    # g puts every policy sample at one end and the reward stops varying with x).
    "spectral-norm": {"disc": {"spectral_norm": True}},
    "gp-10": {"disc": {"gradient_penalty": 10.0}},
    # BCE targets smoothed so that its minimum lies inside the tanh's range (logit 0.85):
    # the bounded projection is not pushed into the tanh's flat ends.
    "label-smoothing-0.6": {"disc": {"label_smoothing": 0.6}},
    # g's inputs standardized by the demos' feature mean and std (halfcheetah's demo
    # velocities reach 27, humanoid's features 118: a tanh first layer saturates on them).
    "normalize-features": {"reward": {"normalize_features": True}},
    # g's measurable space without the action (s: the state alone; ss: the state and the
    # next state): does g separate a fresh policy's uniform actions from the expert's before
    # it separates their speeds, so that the early reward ranks transitions by their
    # actions and not by their progress?
    "space-s": {"reward": {"space": "s"}},
    "space-ss": {"reward": {"space": "ss"}},
    # eq. (5) against 256 atoms drawn from the replay is, between atoms, a sawtooth of the
    # sample's projection (experiments/early_separation.py): the smooth forms rank samples
    # by where g puts them, on the bounded slice as it is
    "transport": {"reward": {"form": "transport"}},
    "potential": {"reward": {"form": "potential"}},
}
# The SWIL configurations of the ablation table, from the authors' pipeline
# (presets.PRESETS["authors"]) with the changes named.
VARIANTS = {
    "authors": {},
    "authors-nearest": FACTORS["nearest"],
    # the authors' pipeline with unit atom weights (the reward stored at collection, no
    # spectral norm): the base of the one-factor variants below ("unit-<factor>")
    "authors-unit-weight": {"reward": {"atom_weight": "unit"}},
    "authors-unbounded-std-unit": {"disc": {"bounded": False},
                                   "reward": {"standardize": True, "atom_weight": "unit"}},
    "authors-nearest-unit-x50": {"reward": {"rule": "nearest", "atom_weight": "unit",
                                            "scale": 50.0}},
    # The smooth transport reward -(x - e_rank(x))^2, on standardized, unbounded slices with
    # the sign of terminations handled by a survival offset (r in ~[0, 4] near the expert)
    # or by DAC's absorbing states; and on the nearest rule with absorbing states (the two
    # absorbing ones were stopped early: imitation/stopped/).
    "authors-transport-std-offset4": {"disc": {"bounded": False},
                                      "reward": {"form": "transport", "standardize": True,
                                                 "atom_weight": "unit", "offset": 4.0}},
    "authors-transport-std-absorbing": {"disc": {"bounded": False},
                                        "reward": {"form": "transport", "standardize": True,
                                                   "atom_weight": "unit", "absorbing": True}},
    "authors-transport-absorbing": {"reward": {"rule": "nearest", "atom_weight": "unit",
                                               "form": "transport", "absorbing": True}},
    # The defaults (the check's configuration, CHECK_VARIANT; config.py's own defaults):
    # unit atom weights and the two single factors that lifted halfcheetah's SWIL most at
    # its check's budget, at once: the reward recomputed per SAC batch (no stale rewards in
    # the replay) and a spectrally normalized projection net (kept off the tanh's ends).
    "authors-unit-weight-relabel-spectral-norm": {"reward": {"atom_weight": "unit",
                                                             "relabel": True},
                                                  "disc": {"spectral_norm": True}},
    # The defaults with a projection that cannot saturate: where the replay and the demos
    # separate completely (humanoid: 244-dim observations, disc_sw2 3.9 of 4 on the bounded
    # slice), a bounded BCE slice puts every policy sample at one end and eq. (5) stops
    # varying with x. Here g's inputs are standardized by the demos' statistics, its slice is
    # an unbounded, spectrally normalized (1-Lipschitz) logit measured in units of its pooled
    # atom std, and the reward is eq. (5) ("-std-nf") or the Kantorovich potential
    # ("potential-"), which is >= 0 on the policy's support and grows toward the demos.
    "defaults-unbounded-std-nf": config.merge(
        {"reward": {"atom_weight": "unit", "relabel": True}, "disc": {"spectral_norm": True}},
        {"disc": {"bounded": False}, "reward": {"standardize": True, "normalize_features": True}}),
    "defaults-potential-std-nf": config.merge(
        {"reward": {"atom_weight": "unit", "relabel": True}, "disc": {"spectral_norm": True}},
        {"disc": {"bounded": False}, "reward": {"form": "potential", "standardize": True,
                                                "normalize_features": True}}),
    # the same without the slice's standardization: the spectrally normalized logit is
    # 1-Lipschitz in the standardized inputs, so its scale is held without it, and the
    # reward shrinks as the policy nears the demos instead of being measured in a pooled
    # std that shrinks with it (where the standardized runs swing between walking and
    # falling once near the demos: walker2d seeds 2-3, humanoid at 128 envs)
    "defaults-potential-unbounded-nf": config.merge(
        {"reward": {"atom_weight": "unit", "relabel": True}, "disc": {"spectral_norm": True}},
        {"disc": {"bounded": False}, "reward": {"form": "potential", "normalize_features": True}}),
    # the potential on the defaults' bounded slice, inputs standardized
    "defaults-potential-nf": config.merge(
        {"reward": {"atom_weight": "unit", "relabel": True}, "disc": {"spectral_norm": True}},
        {"reward": {"form": "potential", "normalize_features": True}}),
    # The Kantorovich-potential reward (rewards/sliced_wasserstein.py: kantorovich_potential)
    # on standardized, unbounded slices, unit weights (the potential is already per
    # probability measure).
    "authors-potential-std": {"disc": {"bounded": False},
                              "reward": {"form": "potential", "standardize": True,
                                         "atom_weight": "unit"}},
    # The reward of the README's main job (presets.PRESETS["probe"]: the potential on the
    # state space X = S, standardized, unbounded slices, unit weights) at the check's sizes
    # and projection-net schedule (the probe's update_every 4 is for its 4 envs).
    "probe-reward": {"disc": {"bounded": False},
                     "reward": {"form": "potential", "space": "s", "standardize": True,
                                "atom_weight": "unit"}},
    # SAC on the ground-truth env reward as its own program (the check's "sac" arm puts it
    # in SWIL's program): what this budget allows at best. Its cells were run with the
    # max-sw preset's fields pinned and the authors' SAC (it reads no SWIL field).
    "sac-env-reward": config.merge({"_from": "cpu", **presets.PRESETS["max-sw"]},
                                   {"algo": "sac", "sac": {"alpha_lr": None,
                                                           "policy_delay": 2}}),
    # The paper's baselines at the check's budget with this project's defaults (their own
    # discriminators and rewards, swil_jax/rewards/baselines.py; BC: 10k gradient steps on
    # the demo, no env steps but its evaluations). Only the "swil" arm (the algorithm as
    # configured) means anything for them.
    **{f"baseline-{algo}": {"_from": "cpu", "algo": algo} for algo in BASELINES},
    # The max-sw preset (max-SW loss, 10 unbounded slices, nearest rule, unit weights,
    # standardized, relabelled per batch, alpha lr 3e-4, no policy delay): the cpu preset +
    # presets.PRESETS["max-sw"]; it differs from the defaults (authors-unit-weight) in all
    # of these.
    "max-sw": {"_from": "cpu", **presets.PRESETS["max-sw"]},
}
# The ablation around the defaults: each single factor changed from authors-unit-weight,
# as "unit-<factor>".
VARIANTS.update({f"unit-{k}": config.merge(VARIANTS["authors-unit-weight"], change)
                 for k, change in FACTORS.items()})
# The arms of a check on the imitation reward alone, by their reward factor (the arms of a
# controlled run, config.ARMS, whose env reward factor is 0): "swil" (the reward as
# configured), "zero" (x 0: SAC's entropy bonus alone), "flipped" (x -1).
ARMS = {name: f for name, (f, g, _) in config.ARMS.items() if g == 0}
# The reference arm "sac" (config.ARMS): the SWIL reward zeroed and the env's own reward
# added (train's env_reward_factors): SAC on the env reward with the same seeds, SAC settings
# and budget, in the same program; what the budget allows a reward to reach.
ENV_ARMS = {name: (f, g) for name, (f, g, _) in config.ARMS.items() if g != 0}
# An extra arm "x<a>" or "x<a>/<b>" multiplies the variant's reward by a or a/b: a reward-
# scale row of the ablation in the same program (e.g. authors-unit-weight's x1/256 is the
# authors' 1/n atom weights at n = 256 atoms: that weight only divides the reward by n).
_SCALED_ARM = re.compile(r"x(\d+(?:\.\d+)?)(?:/(\d+(?:\.\d+)?))?")


def arm_factor(arm: str) -> float:
  """The reward factor of an arm: ARMS, ENV_ARMS, or a scaled arm x<a>[/<b>] (a / b)."""
  if arm in ARMS:
    return ARMS[arm]
  if arm in ENV_ARMS:
    return ENV_ARMS[arm][0]
  m = _SCALED_ARM.fullmatch(arm)
  if m is None or float(m.group(1)) == 0 or (m.group(2) is not None and float(m.group(2)) == 0):
    raise ValueError(f"unknown arm {arm!r}; valid: {', '.join([*ARMS, *ENV_ARMS])}, or x<a>[/<b>] "
                     "(the reward times a/b, a and b positive, e.g. x4 or x1/256)")
  return float(m.group(1)) / (float(m.group(2)) if m.group(2) else 1.0)


def arm_env_factor(arm: str) -> float:
  """The weight of the env's own reward in an arm (0 but for ENV_ARMS)."""
  return ENV_ARMS[arm][1] if arm in ENV_ARMS else 0.0


def arm_cycle_factors(n: int) -> list[float]:
  """The reward factors of n arms taking ARMS in turn (1, 0, -1, 1, ...): the arms the
  profiling scripts vmap."""
  cycle = list(ARMS.values())
  return [cycle[i % len(cycle)] for i in range(n)]


# The check's env steps per seed on an env that ENV_STEPS does not name.
DEFAULT_STEPS = 300_000
# The per-env budget in env steps per seed (16 envs, UTD 1, SAC nets 64 x 64, 2 seeds, 4
# arms: 8 runs in one program), chosen from this 2-core CPU's measured throughput at
# that config (`python experiments/profile_step.py --env ENV --arms 4 --only physics,sac`,
# env steps/s of all 8 runs: physics alone / SAC updates alone):
#   hopper      6487 / 1056 (3 arms)  -> 300k: ~45 min for 4 arms
#   walker2d    1832 / 1084           -> 300k: ~60 min (SWIL's seed 1 imitated from ~270k)
#   halfcheetah  973 /  651 (measured while tests ran on the other core) -> 80k: ~25 min
#   ant         7794 / 1227           -> 300k: ~45 min on one device; measured 1289 s for the
#                                        4 arms on 2 host devices (--cpu-devices 2)
#   humanoid     479 /  308 (3 arms)  -> 60k: ~40 min for 3 arms, far below its preset's
#                                        1M steps (a GPU budget): a CPU-sized look only
ENV_STEPS = {"hopper": 300_000, "walker2d": 300_000, "halfcheetah": 80_000,
             "humanoid": 60_000}
# The check's budget (imitation_check.py's defaults: UTD 1, SAC nets 64 x 64).
CHECK_UTD, CHECK_HIDDEN = 1.0, 64

# The variant whose three-arm run is THE imitation check (unsuffixed JSON/PNG): the one
# that came closest to passing in experiments/results/imitation_ablation.md.
CHECK_VARIANT = "authors-unit-weight-relabel-spectral-norm"
# The variant whose checks an env preset holds (presets.ENV_PRESETS[env]: its SWIL and SAC
# fields are that variant's; tests/test_experiments.py checks it): `--env humanoid` runs
# what humanoid's GPU checks of it ran.
ENV_PRESET_VARIANTS = {"humanoid": "defaults-potential-std-nf"}


def env_variant(env: str) -> str:
  """The variant `env`'s preset holds: ENV_PRESET_VARIANTS[env], else the defaults'."""
  return ENV_PRESET_VARIANTS.get(env, CHECK_VARIANT)


def variant_config(env: str, variant: str, arm: str, a: argparse.Namespace):
  """The config of one arm of a variant on `env` at the budget of imitation_check.py's
  flags `a` (backend, steps, eval_every, seed, utd, num_envs, hidden; demos, buffer and
  checkpoint_every if given: without checkpoint_every, no checkpoints)."""
  over = VARIANTS[variant]
  base = {"env": {"name": env, "backend": a.backend}, "total_steps": a.steps,
          "eval_every": a.eval_every, "num_demos": 1, "seed": a.seed,
          # checkpoints do not change a run's numbers (the bitwise resume tests), so they
          # tag no cell: a check stopped by a signal resumes from its last one when rerun
          "checkpoint_every": getattr(a, "checkpoint_every", None) or 0}
  if getattr(a, "demos", None):
    base["demos"] = a.demos
  budget = {k: v for k, v in (("utd_ratio", a.utd), ("num_envs", a.num_envs),
                              ("buffer_size", getattr(a, "buffer", None))) if v is not None}
  if a.hidden is not None:   # SAC's policy and Q nets, [H, H]
    budget["sac"] = {"policy_hidden": [a.hidden] * 2, "q_hidden": [a.hidden] * 2}
  merged = presets.PRESETS["cpu"]
  if over.get("_from") == "cpu":   # a reference, a baseline or max-sw: cpu preset + over
    merged = config.merge(merged, {k: v for k, v in over.items() if k != "_from"})
  else:   # the authors' pipeline (+ one change) at the cpu sizes, UTD 0.25
    merged = config.merge(config.merge(presets.PRESETS["authors"], over),
                                 presets.PRESETS["cpu"])
  cfg = config.config_from_dict(config.merge(merged, {**base, **budget}))
  # the whole SWIL reward (offset included) is multiplied by the arm's factor
  return config.with_reward_factor(cfg, arm_factor(arm))


def check_config(env: str, variant: str = CHECK_VARIANT) -> config.TrainConfig:
  """The check's SWIL config on `env` (of `variant`, by default the check's) with
  imitation_check.py's defaults (MJX, the env's ENV_STEPS, UTD 1, SAC nets 64 x 64,
  evaluations every 25k steps): what the profiling scripts time."""
  a = argparse.Namespace(backend="mjx", steps=ENV_STEPS.get(env, DEFAULT_STEPS),
                         eval_every=25_000, seed=0, utd=CHECK_UTD, num_envs=None,
                         hidden=CHECK_HIDDEN)
  return variant_config(env, variant, "swil", a)


# ----------------------------------------------------------------------------- timing

def wall_seconds(fn) -> float:
  t0 = time.perf_counter()
  fn()
  return time.perf_counter() - t0


def jaxpr_dots(closed) -> tuple[list[dict], list[str]]:
  """Every dot_general the program runs, from its jaxpr: [{lhs, rhs, dims, count}] (count:
  executions per call, scan lengths multiplied in) and notes on what was not counted
  exactly (cond branches: each counted as if it ran; while loops: once)."""
  dots: dict[tuple, int] = {}
  notes: list[str] = []

  def sub_jaxprs(eqn):
    for v in eqn.params.values():
      for x in (v if isinstance(v, (tuple, list)) else (v,)):
        if isinstance(x, jax.extend.core.ClosedJaxpr):
          yield x.jaxpr
        elif isinstance(x, jax.extend.core.Jaxpr):
          yield x

  def walk(jaxpr, mult: int) -> None:
    for eqn in jaxpr.eqns:
      name = eqn.primitive.name
      if name == "dot_general":
        lhs, rhs = (v.aval for v in eqn.invars)
        (lc, rc), (lb, rb) = eqn.params["dimension_numbers"]
        key = (tuple(lhs.shape), tuple(rhs.shape), str(lhs.dtype),
               ((tuple(lc), tuple(rc)), (tuple(lb), tuple(rb))))
        dots[key] = dots.get(key, 0) + mult
        continue
      inner = mult * eqn.params["length"] if name == "scan" else mult
      if name in ("cond", "while") and name not in notes:
        notes.append(name)
      for sub in sub_jaxprs(eqn):
        walk(sub, inner)

  walk(closed.jaxpr, 1)
  return [{"lhs": list(k[0]), "rhs": list(k[1]), "dtype": k[2],
           "dims": [[list(x) for x in pair] for pair in k[3]], "count": n}
          for k, n in dots.items()], notes


def _dims(d: dict) -> tuple:
  """dot `d`'s dimension_numbers as lax.dot_general takes them."""
  return tuple(tuple(tuple(x) for x in pair) for pair in d["dims"])


def dot_flops(d: dict) -> int:
  """FLOPs of one execution of dot `d` (2 x output size x contracted size)."""
  (lc, rc), (lb, rb) = _dims(d)
  out = 1
  for i, n in enumerate(d["lhs"]):
    if i not in lc:
      out *= n
  for i, n in enumerate(d["rhs"]):
    if i not in rc and i not in rb:
      out *= n
  contracted = 1
  for i in lc:
    contracted *= d["lhs"][i]
  return 2 * out * contracted


def dots_alone_program(dots: list[dict]):
  """A zero-argument function that runs exactly `dots` (each its `count` times) and nothing
  else, compiled and warmed up: one program, each distinct dot in its own scan, each
  execution depending on the previous one through a scalar added to the smaller operand
  (so none is hoisted or removed). Dots with no FLOPs (a zero-size dimension: MJX's empty
  contact or constraint sets) are left out."""
  dots = [d for d in dots if dot_flops(d) > 0]
  operands = []
  for i, d in enumerate(dots):
    k1, k2 = jax.random.split(jax.random.key(i))
    operands.append((jax.random.normal(k1, d["lhs"], d["dtype"]),
                     jax.random.normal(k2, d["rhs"], d["dtype"])))

  def run(ops):
    total = jnp.zeros(())
    for d, (lhs, rhs) in zip(dots, ops):
      dims = _dims(d)
      small_lhs = lhs.size <= rhs.size

      def body(c, _, lhs=lhs, rhs=rhs, dims=dims, small_lhs=small_lhs):
        l, r = (lhs + c, rhs) if small_lhs else (lhs, rhs + c)
        out = jax.lax.dot_general(l, r, dims)
        return out.ravel()[0] * 1e-30, None
      c, _ = jax.lax.scan(body, jnp.zeros((), lhs.dtype), None, length=d["count"])
      total = total + c
    return total
  f = jax.jit(run).lower(operands).compile()
  f(operands).block_until_ready()
  return lambda: f(operands).block_until_ready()


def dots_alone_seconds(dots: list[dict], repeats: int) -> float:
  """Best wall time over `repeats` calls of `dots_alone_program(dots)`."""
  run = dots_alone_program(dots)
  return min(wall_seconds(run) for _ in range(repeats))


# ----------------------------------------------------------------------------- Brax experts

PathLike = Union[str, os.PathLike]
EPISODE_LENGTH = 1000


@dataclasses.dataclass(frozen=True)
class PPOPreset:
  """Arguments of `brax.training.agents.ppo.train.train` (+ network sizes)."""
  num_timesteps: int
  num_evals: int
  num_envs: int
  batch_size: int
  unroll_length: int
  num_minibatches: int
  num_updates_per_batch: int
  discounting: float
  learning_rate: float
  entropy_cost: float
  reward_scaling: float
  normalize_observations: bool = True
  num_eval_envs: int = 128
  clipping_epsilon: float = 0.3
  gae_lambda: float = 0.95
  max_grad_norm: Optional[float] = None
  policy_hidden_layer_sizes: tuple[int, ...] = (32,) * 4
  value_hidden_layer_sizes: tuple[int, ...] = (256,) * 5
  activation: str = "swish"
  source: str = ""

  @property
  def steps_per_epoch(self) -> int:
    per_update = self.batch_size * self.unroll_length * self.num_minibatches
    updates = math.ceil(self.num_timesteps / (max(self.num_evals - 1, 1)
                                              * per_update))
    return updates * per_update


@dataclasses.dataclass(frozen=True)
class SACPreset:
  """Arguments of `brax.training.agents.sac.train.train` (+ network sizes)."""
  num_timesteps: int
  num_evals: int
  num_envs: int
  batch_size: int
  grad_updates_per_step: int
  discounting: float
  learning_rate: float
  reward_scaling: float
  max_replay_size: int
  min_replay_size: int
  tau: float = 0.005
  normalize_observations: bool = True
  num_eval_envs: int = 128
  hidden_layer_sizes: tuple[int, ...] = (256, 256)
  activation: str = "relu"
  q_network_layer_norm: bool = False
  source: str = ""

  @property
  def steps_per_epoch(self) -> int:
    prefill = -(-self.min_replay_size // self.num_envs) * self.num_envs
    actor_steps = -(-(self.num_timesteps - prefill)
                    // (max(self.num_evals - 1, 1) * self.num_envs))
    return actor_steps * self.num_envs


Preset = Union[PPOPreset, SACPreset]


def policy_spec(preset: Preset, obs_size: int, action_size: int
                ) -> brax_compat.PolicySpec:
  """The network description saved next to the policy params."""
  if isinstance(preset, PPOPreset):
    return brax_compat.PolicySpec(
        algo="ppo", obs_size=obs_size, action_size=action_size,
        normalize_observations=preset.normalize_observations,
        network_kwargs={
            "policy_hidden_layer_sizes": list(preset.policy_hidden_layer_sizes),
            "value_hidden_layer_sizes": list(preset.value_hidden_layer_sizes),
            "activation": preset.activation})
  return brax_compat.PolicySpec(
      algo="sac", obs_size=obs_size, action_size=action_size,
      normalize_observations=preset.normalize_observations,
      network_kwargs={"hidden_layer_sizes": list(preset.hidden_layer_sizes),
                      "activation": preset.activation,
                      "q_network_layer_norm": preset.q_network_layer_norm})


def _trainer_kwargs(preset: Preset, spec: brax_compat.PolicySpec) -> dict:
  import functools
  kwargs = {k: v for k, v in dataclasses.asdict(preset).items()
            if k not in ("source", "policy_hidden_layer_sizes",
                         "value_hidden_layer_sizes", "hidden_layer_sizes",
                         "activation", "q_network_layer_norm")}
  factory_kwargs = brax_compat.factory_kwargs(spec)  # pylint: disable=protected-access
  if isinstance(preset, PPOPreset):
    from brax.training.agents.ppo import networks as ppo_networks
    kwargs["network_factory"] = functools.partial(
        ppo_networks.make_ppo_networks, **factory_kwargs)
  else:
    from brax.training.agents.sac import networks as sac_networks
    kwargs["network_factory"] = functools.partial(
        sac_networks.make_sac_networks, **factory_kwargs)
  return kwargs


@contextlib.contextmanager
def capture_eval_params():
  """Records the params each Brax eval ran with (both trainers evaluate
  through `acting.Evaluator.run_evaluation(policy_params, ...)` right before
  calling `progress_fn`)."""
  from brax.training import acting
  box = {}
  original = acting.Evaluator.run_evaluation

  def run_evaluation(self, policy_params, *args, **kwargs):
    box["params"] = policy_params
    return original(self, policy_params, *args, **kwargs)

  acting.Evaluator.run_evaluation = run_evaluation
  try:
    yield box
  finally:
    acting.Evaluator.run_evaluation = original


class _Stop(Exception):
  """Raised from progress_fn to end training at an eval boundary."""

  def __init__(self, status: str):
    super().__init__(status)
    self.status = status


# The packages that shape the expert (their versions go into expert.json).
EXPERT_PACKAGES = ("jax", "jaxlib", "brax", "mujoco", "mujoco-mjx", "flax", "optax",
            "orbax-checkpoint", "numpy")


def device_info() -> dict:
  dev = jax.devices()[0]
  return {"platform": dev.platform, "device_kind": dev.device_kind,
          "device_count": jax.device_count()}


def _finite(x) -> Optional[float]:
  x = float(x)
  return x if math.isfinite(x) else None


def train_expert(env_name: str, algo: str, preset: Preset, out_dir: PathLike,
                 *, backend: str = "mjx", seed: int = 0,
                 budget_s: Optional[float] = None, preset_kind: str = "",
                 command: str = "", start: Optional[float] = None) -> dict:
  """Trains one expert; writes policy/, policy.json, curve.json, expert.json.

  Args:
    env_name: Brax env name (ENVS).
    algo: "ppo" or "sac" (must match the preset type).
    preset: trainer settings.
    out_dir: the expert directory (created).
    backend: Brax backend ("mjx", "positional", ...).
    seed: trainer seed.
    budget_s: soft wall-clock budget in seconds from `start`, or None.
    preset_kind: recorded in expert.json ("gpu"/"cpu").
    command: recorded in expert.json.
    start: the `time.monotonic()` that the budget and the timings count from (train_expert.py:
      its process start, before its imports); None: this call's start.

  Returns:
    The expert.json record.

  Raises:
    ValueError: algo and preset disagree.
  """
  start = time.monotonic() if start is None else start
  want = PPOPreset if algo == "ppo" else SACPreset
  if not isinstance(preset, want):
    raise ValueError(f"algo {algo!r} needs a {want.__name__}, got "
                     f"{type(preset).__name__}")
  brax_compat.install_shims()
  from brax import envs
  if algo == "ppo":
    from brax.training.agents.ppo import train as trainer
  else:
    from brax.training.agents.sac import train as trainer
  out = pathlib.Path(out_dir)
  out.mkdir(parents=True, exist_ok=True)
  t_env = time.monotonic()
  env = envs.get_environment(env_name, backend=backend)
  env_build_s = time.monotonic() - t_env
  spec = policy_spec(preset, int(env.observation_size), int(env.action_size))
  curve: list[dict] = []
  best = {"eval_return": -math.inf}
  record = {
      "env": env_name, "algo": algo, "backend": backend, "seed": seed,
      "episode_length": EPISODE_LENGTH, "preset_kind": preset_kind,
      "preset": dataclasses.asdict(preset),
      "steps_per_epoch": preset.steps_per_epoch,
      "obs_size": spec.obs_size, "action_size": spec.action_size,
      "budget_s": budget_s, "status": "running", "device": device_info(),
      "versions": runlog.package_versions(EXPERT_PACKAGES), "command": command,
      "created": datetime.datetime.now(datetime.timezone.utc)
                 .replace(microsecond=0).isoformat(),
  }
  timings = {"process_to_env_s": round(t_env - start, 2),
             "env_build_s": round(env_build_s, 2)}

  def summarize(status: str) -> dict:
    record["status"] = status
    record["env_steps"] = curve[-1]["env_steps"] if curve else 0
    record["num_evals_done"] = len(curve)
    if curve:
      record["final"] = {k: curve[-1][k] for k in
                         ("env_steps", "eval_return", "eval_return_std")}
    if "env_steps" in best:
      record["best"] = dict(best)
    walls = [p["wall_s"] for p in curve]
    intervals = np.diff(walls) if len(walls) > 1 else np.array([])
    t = dict(timings)
    if walls:
      t["first_eval_wall_s"] = walls[0]
    if len(intervals) >= 1:
      t["first_epoch_s"] = round(float(intervals[0]), 2)
    if len(intervals) >= 3:
      typical = float(np.median(intervals[1:]))
      t["typical_epoch_s"] = round(typical, 2)
      t["compile_estimate_s"] = round(float(intervals[0]) - typical, 2)
    t["eval_s_total"] = round(sum(p["eval_s"] for p in curve), 2)
    t["total_s"] = round(time.monotonic() - start, 2)
    record["timings"] = t
    sps = [p["sps"] for p in curve[2:] if p["sps"]]
    record["sps_median"] = float(np.median(sps)) if sps else None
    return record

  def progress(step: int, metrics: dict) -> None:
    now = time.monotonic()
    ret = float(metrics["eval/episode_reward"])
    point = {
        "env_steps": int(step),
        "eval_return": _finite(ret),
        "eval_return_std": _finite(metrics["eval/episode_reward_std"]),
        "eval_episode_length": _finite(metrics["eval/avg_episode_length"]),
        "wall_s": round(now - start, 2),
        "eval_s": round(float(metrics["eval/epoch_eval_time"]), 3),
        "sps": _finite(metrics.get("training/sps", 0.0)) or None,
    }
    curve.append(point)
    print(f"[{env_name}/{algo}] {point['wall_s']:7.1f}s step {step:>10d} "
          f"eval {ret:9.2f} +/- {point['eval_return_std'] or 0:7.2f} "
          f"len {point['eval_episode_length'] or 0:6.1f} "
          f"sps {point['sps'] or 0:9.0f}", flush=True)
    if point["eval_return"] is not None and ret > best["eval_return"]:
      params = box["params"]
      best.update(env_steps=int(step), eval_return=ret,
                  eval_return_std=point["eval_return_std"])
      brax_compat.save_policy(
          out, spec, params[0], params[1],
          info={"env": env_name, "backend": backend, "env_steps": int(step),
                "eval_return": ret, "eval_return_std": point["eval_return_std"],
                "deterministic_eval_episodes": preset.num_eval_envs})
    fileio.write_json_atomic(out / "curve.json", curve)
    fileio.write_json_atomic(out / "expert.json", summarize("running"))
    if point["eval_return"] is None:
      raise _Stop("diverged")
    if budget_s is not None:
      intervals = np.diff([p["wall_s"] for p in curve])
      if len(intervals) == 0:
        next_epoch = 0.0  # unknown before the first epoch
      elif len(intervals) == 1:
        next_epoch = 0.6 * float(intervals[0])  # the first one compiled
      else:
        next_epoch = float(intervals[-1])
      if now - start + next_epoch + 5.0 > budget_s:
        raise _Stop("budget")

  kwargs = _trainer_kwargs(preset, spec)
  status = "completed"
  t_train = time.monotonic()
  timings["process_to_train_s"] = round(t_train - start, 2)
  with capture_eval_params() as box:
    try:
      trainer.train(env, episode_length=EPISODE_LENGTH, seed=seed,
                    deterministic_eval=True, max_devices_per_host=1,
                    progress_fn=progress, **kwargs)
    except _Stop as stop:
      status = stop.status
  timings["train_call_s"] = round(time.monotonic() - t_train, 2)
  result = summarize(status)
  fileio.write_json_atomic(out / "expert.json", result)
  return result


# ----------------------------------------------------------------------------- behaviour

def demo_behaviour(demo_dir: str, env_name: str) -> dict:
  """Episode length and forward velocity of the demonstrations in `demo_dir` (all of the
  file's episodes): the mean over episodes of each episode's length and of its mean
  obs[FORWARD_VELOCITY_OBS_INDEX[env]] (the figure `run_behaviour` reads off a policy)."""
  from swil_jax import demos as demos_lib
  from swil_jax import rollout
  d = demos_lib.load_demos(demo_dir, env_name=env_name)
  idx = rollout.FORWARD_VELOCITY_OBS_INDEX[env_name]
  ids = np.asarray(d.episode_ids)
  lengths, velocity = [], []
  for e in np.unique(ids):
    obs = np.asarray(d.observations)[ids == e]
    lengths.append(len(obs))
    velocity.append(float(obs[:, idx].mean()))
  return {"episodes": len(lengths), "length_mean": float(np.mean(lengths)),
          "forward_velocity_mean": float(np.mean(velocity))}


def run_behaviour(run_dir: Path, *, episodes: int = 10, seed: int = 12345) -> dict:
  """The final deterministic policies of every run in `run_dir` (policy/ + policy.json),
  `episodes` episodes each of the base env (no auto-reset, each until its first done or
  the time limit): per run the mean return, episode length and forward velocity
  (rollout.evaluate_behaviour), as lists with one entry per run."""
  from swil_jax import policy, rollout
  from swil_jax import sac as sac_lib
  states, nets, info = policy.load_policies(run_dir)
  env = rollout.make_env(info.env)
  idx = rollout.FORWARD_VELOCITY_OBS_INDEX[info.env.name]

  def one(st, key):
    act = lambda obs: sac_lib.act(nets, st, obs, None, deterministic=True)
    return rollout.evaluate_behaviour(env, act, key, num_episodes=episodes,
                                      episode_length=info.env.episode_length,
                                      velocity_index=idx)
  keys = jax.random.split(jax.random.key(seed), info.seeds)
  returns, lengths, velocity = jax.device_get(jax.jit(jax.vmap(one))(states, keys))
  return {"episodes": episodes, "seed": seed,
          "return_mean_per_run": returns.mean(axis=1).tolist(),
          "length_mean_per_run": lengths.mean(axis=1).tolist(),
          "forward_velocity_mean_per_run": velocity.mean(axis=1).tolist()}


# ----------------------------------------------------------------------------- statistics

def iqm(x: Any) -> float:
  """Interquartile mean: the mean of the middle 50% of the values (floor(n/4) dropped at
  each end, as scipy.stats.trim_mean(x, 0.25)); the plain mean for fewer than 4."""
  x = np.sort(np.asarray(x, np.float64).ravel())
  k = int(0.25 * len(x))
  return float(x[k:len(x) - k].mean())


def bootstrap_ci(x: Any, stat: Callable[[np.ndarray], float] = iqm, *, samples: int = 10_000,
                 level: float = 0.95, seed: int = 0) -> tuple[float, float]:
  """Percentile bootstrap confidence interval of `stat` over the values x (the seeds):
  `samples` resamples of len(x) values drawn with replacement, the (1-level)/2 and
  (1+level)/2 quantiles of the statistic over them."""
  x = np.asarray(x, np.float64).ravel()
  if len(x) == 0:
    raise ValueError("bootstrap_ci needs at least one value")
  rng = np.random.default_rng(seed)
  draws = rng.integers(0, len(x), size=(samples, len(x)))
  values = np.array([stat(x[d]) for d in draws])
  lo, hi = np.quantile(values, [(1 - level) / 2, (1 + level) / 2])
  return float(lo), float(hi)

"""Does SWIL imitate? One CPU-sized benchmark whose controls must fail in the same run.

  python experiments/imitation_check.py --env walker2d            # 4 arms, one program
  python experiments/imitation_check.py --env hopper --demos DIR    # another demo set
  python experiments/imitation_check.py --variants authors,unit-relabel --arms swil  # rows
  python experiments/imitation_check.py --variants baseline-dac --arms swil   # a baseline
  python experiments/imitation_check.py --env walker2d --render-only   # tables + PNGs + behaviour

Each *variant* is one SWIL configuration (VARIANTS: the authors' pipeline, that pipeline
with the changes named, "unit-<factor>": one FACTORS change from the defaults
authors-unit-weight, and the max-sw preset) or a baseline ("baseline-<algo>"); the variants,
arms and budgets are experiments/common.py's (profile_step.py times the same). Each variant
runs up to four *arms* with the same seeds: "swil" (the reward as configured), "zero"
(reward x 0: SAC's entropy bonus alone), "flipped" (reward x -1) and "sac" (the reward x 0
plus the env's own reward: SAC on the env reward, the reference of what the budget
allows), and any scaled arm "x<a>[/<b>]" (reward x a/b: a reward-scale row of the
ablation table). After training, each arm's final policies are rolled out
(--behaviour-episodes deterministic episodes) for the behaviour figure: episode length
and forward velocity as ratios to the demonstrations' own; the check table
(experiments/results/imitation_table.md) has one row per env. An arm is one `train()` call
with `--seeds` seeds vmapped; arms run one after the other in this process. With
`--one-program`, a SWIL variant's arms (those whose cell JSON is missing) run as ONE
`train(cfg, seeds=S, reward_factors=...)` call instead (runs a * S + j: arm a, seed j, the
same seeds in every arm; run dir `<work>/<env>_<variant>_<arm>+<arm>...<tag>`), and its
per-seed arrays are split back into the same per-arm cell JSONs (wall_seconds: the arm's
share of the program's wall time; train_seconds: the whole program's).

Benchmark (fixed budget, this 2-core CPU): hopper on MJX from `data/hopper` (1 demo),
the `cpu` preset's sizes (16 envs, batch 256, learning_starts 2000, 4 eval episodes) at
UTD 1 with SAC nets of 64 x 64 (`--utd 1 --hidden 64`, the defaults), 300k env steps per
seed (`--steps`), an eval every `--eval-every` steps, the arms as one program. At this
budget SAC on the env's own reward reaches 1.07 (variant sac-env-reward), so the bar is
reachable; at the cpu preset's budget (UTD 0.25, 256 x 256 nets, 150k steps: untagged
cells) it reached 0.19 and no configuration could pass. Normalized return = eval return / the
demo's return (2900.7 for hopper).

On a CPU the cores run as separate XLA host devices of one thread each, the runs sharded
over them (`--cpu-devices`, swil_jax/cpu_devices.py: ~2x faster per chunk on this 2-core
machine; the same maths, other float rounding).

Writes, per (variant, arm), a cell JSON + run dir under experiments/results/imitation/
(skipped when it exists, so an interrupted check resumes: with `--checkpoint-every` a
stopped program continues from its last checkpoint, else from its start); per variant with all three
arms `experiments/results/imitation_check_<env>_<platform>[_<variant>].json` (the
CHECK_VARIANT has no suffix) and a PNG of the arms beside it; and
experiments/results/imitation_ablation.md, the table of every variant's swil arm.
Pass criteria: swil mean normalized >= 0.70 and both controls <= 0.40.
"""
import argparse
import dataclasses
import math
import sys
import json
import time
from pathlib import Path
from typing import Optional

import jax
import numpy as np

from swil_jax import config, cpu_devices, fileio, preempt, presets
from swil_jax import demos as demos_lib

if __package__:   # python -m experiments.<script>, or imported as experiments.<script>
  from . import common
else:             # python experiments/<script>.py: Python imports from its folder first
  import common

PASS_SWIL, PASS_CONTROL = 0.70, 0.40
# Against the same program's SAC reference arm: SWIL's mean >= PASS_REFERENCE x its.
PASS_REFERENCE = 0.8
# The cpu preset's budget (its UTD 0.25, the config's 256 x 256 SAC nets, 150k steps): its
# cells carry no budget tag.
CPU_PRESET_UTD = presets.PRESETS["cpu"]["utd_ratio"]
CPU_PRESET_HIDDEN = config.SACConfig().q_hidden[0]
CPU_PRESET_STEPS = 150_000


def _split_line(line: dict, lo: int, hi: int) -> dict:
  """One metrics line of an arms program cut to runs [lo, hi): per-seed lists sliced,
  their means recomputed (k_per_seed -> k or k_mean)."""
  out = dict(line)
  for k, v in line.items():
    if k.endswith("_per_seed") and isinstance(v, list):
      out[k] = v[lo:hi]
      base = k[: -len("_per_seed")]
      for mean_key in (base, base + "_mean"):
        if mean_key in line:
          out[mean_key] = float(np.mean(v[lo:hi]))
  return out


def run_arms_program(env: str, variant: str, arms: list[str], a: argparse.Namespace,
                     cells: Path, work: Path) -> None:
  """The missing arms of a SWIL variant in one train() call, written as per-arm cells."""
  tag = budget_tag(a)
  todo = [arm for arm in arms
          if not common.result_path(cells, cell_name(env, variant, arm, tag)).exists()]
  for arm in sorted(set(arms) - set(todo), key=arms.index):
    print(f"[skip] {cell_name(env, variant, arm, tag)}: its JSON exists", flush=True)
  if not todo:
    return
  cfg = common.variant_config(env, variant, "swil", a)   # factor 1: the variant as configured
  factors = [common.arm_factor(arm) for arm in todo]
  env_factors = [common.arm_env_factor(arm) for arm in todo]
  env_factors = env_factors if any(env_factors) else None
  name = f"{env}_{variant}_{'+'.join(map(arm_slug, todo))}{tag}"
  run_dir = work / name
  resume = (run_dir / "config.json").exists()
  print(f"[run] {name} seeds={a.seeds} reward_factors={factors} env_reward_factors="
        f"{env_factors} resume={resume}", flush=True)
  t0 = time.time()
  try:
    result = common.train.train(cfg, seeds=a.seeds, reward_factors=factors,
                                env_reward_factors=env_factors, out_dir=str(run_dir),
                                resume=resume, progress=True)
  except preempt.TrainingStopped as e:   # SIGTERM / SIGINT: the chunk in flight was logged
    again = ("rerun this check's command: it resumes the program from its last checkpoint "
             "and writes its cells" if e.progress_saved
             else "rerun this check's command: it starts the program again "
                  "(--checkpoint-every N keeps progress)")
    print(f"[stopped] {name} after chunk {e.chunk}: {e}; {again} (its run directory: "
          f"{run_dir})", file=sys.stderr, flush=True)
    sys.exit(e.exit_code)
  wall = time.time() - t0
  summary = json.loads((run_dir / "summary.json").read_text())
  stored = json.loads((run_dir / "config.json").read_text())
  lines = [json.loads(x) for x in (run_dir / "metrics.jsonl").read_text().splitlines()]
  s = a.seeds
  for i, arm in enumerate(todo):
    lo, hi = i * s, (i + 1) * s
    arm_cfg = config.with_reward_factor(cfg, common.arm_factor(arm))
    norm = result.normalized_return[lo:hi] if result.normalized_return is not None else None
    arm_lines = [_split_line(m, lo, hi) for m in lines]
    cell = cell_name(env, variant, arm, tag)
    record = common.cell_record(cell, arm_cfg, seeds=s, summary=summary,
                                eval_returns=result.eval_returns[lo:hi], normalized=norm,
                                metrics=arm_lines, wall=wall / len(todo))
    record.update({
        "variant": variant, "arm": arm, "budget": tag,
        "env_reward_factor": common.arm_env_factor(arm),
        "one_program": {"run": name, "arms": todo, "reward_factors": factors,
                        "env_reward_factors": env_factors,
                        "runs": [lo, hi], "wall_seconds": wall},
    })
    keep = cells / "runs" / cell
    keep.mkdir(parents=True, exist_ok=True)
    fileio.atomic_write(keep / "config.json", json.dumps(
        dict(stored, config=dataclasses.asdict(arm_cfg), one_program=record["one_program"]),
        indent=2))
    fileio.atomic_write(keep / "metrics.jsonl", "".join(json.dumps(m) + "\n" for m in arm_lines))
    fileio.atomic_write(keep / "summary.json", json.dumps(_split_line(summary, lo, hi), indent=2))
    fileio.atomic_write(common.result_path(cells, cell), json.dumps(record, indent=2))
    print(f"[done] {cell}: return {record['return_mean']:.1f} +/- {record['return_std']:.1f}, "
          f"normalized {record['normalized_mean']} (one program, {wall:.0f}s)", flush=True)


def budget_tag(a: argparse.Namespace) -> str:
  """'' for the cpu preset's budget (UTD 0.25, 256 x 256 nets, 150k steps); else
  e.g. '_utd1-300k-h64' (UTD, thousands of steps, -e<envs> and -h<hidden> if not the
  cpu preset's 16 envs and 256 x 256 nets, -b<thousands> if not its 100k replay, -s<seed>
  if the base seed is not 0: another set of seeds).
  `check_tag` is an env's own check budget."""
  utd = a.utd if a.utd is not None else CPU_PRESET_UTD
  hidden = a.hidden if a.hidden is not None else CPU_PRESET_HIDDEN
  buffer = getattr(a, "buffer", None)
  seed = getattr(a, "seed", 0)
  if (utd, a.num_envs, hidden, a.steps, buffer, seed) == (
      CPU_PRESET_UTD, None, CPU_PRESET_HIDDEN, CPU_PRESET_STEPS, None, 0):
    return ""
  envs = "" if a.num_envs is None else f"-e{a.num_envs}"
  nets = "" if hidden == CPU_PRESET_HIDDEN else f"-h{hidden}"
  replay = "" if buffer is None else f"-b{buffer // 1000}k"
  demos = f"-d{Path(a.demos).name}" if getattr(a, "demos", None) else ""
  seeds = "" if seed == 0 else f"-s{seed}"
  return f"_utd{utd:g}-{a.steps // 1000}k{envs}{nets}{replay}{demos}{seeds}"


def arm_slug(arm: str) -> str:
  """An arm's name in file names (x1/256 -> x1over256)."""
  return arm.replace("/", "over")


def cell_name(env: str, variant: str, arm: str, tag: str = "") -> str:
  return f"{env}_{variant}_{arm_slug(arm)}{tag}"


def check_tag(env: str) -> str:
  """The budget tag of `env`'s own check (its ENV_STEPS budget at the check's UTD and nets):
  that check's summary is the unsuffixed imitation_check_<env>_<platform>.json."""
  steps = common.ENV_STEPS.get(env, common.DEFAULT_STEPS)
  return f"_utd{common.CHECK_UTD:g}-{steps // 1000}k-h{common.CHECK_HIDDEN}"


def summary_path(results_root: Path, env: str, platform: str, variant: str,
                 tag: str = "") -> Path:
  suffix = "" if variant == common.CHECK_VARIANT and tag == check_tag(env) else f"_{variant}{tag}"
  return results_root / f"imitation_check_{env}_{platform}{suffix}.json"


def arm_summary(rec: dict) -> dict:
  curve = rec["curve"]
  norm = np.array([c["normalized_per_seed"] for c in curve])       # [evals, seeds]
  return {
      "normalized_per_seed": rec["normalized_per_seed"],
      "normalized_mean": rec["normalized_mean"],
      "return_per_seed": rec["return_per_seed"],
      "best_normalized_per_seed": norm.max(axis=0).tolist(),
      "last2_normalized_mean": float(norm[-2:].mean()),
      "curve": {"env_steps": [c["env_steps"] for c in curve],
                "normalized_per_seed": norm.T.tolist(),
                "reward_mean": [c["reward_mean"] for c in curve]},
      "wall_seconds": rec["wall_seconds"], "train_seconds": rec["train_seconds"],
      "env_steps_per_second": rec["seeds"] * rec["env_steps"] / rec["train_seconds"],
      "commit": rec["commit"], "cell": rec["name"],
      "behaviour": rec.get("behaviour"),
  }


def add_behaviour(cells: Path, env: str, variant: str, tag: str, work: Path,
                  demo_dir: str, episodes: int) -> None:
  """Adds the behaviour figure to every arm cell of (env, variant, tag) that lacks one:
  its final policies' deterministic episodes (common.run_behaviour, read from the arms
  program's run directory under `work`) beside the demonstrations' own
  (common.demo_behaviour): episode length and forward velocity, and their ratios."""
  demos = None
  by_run: dict = {}
  for arm in [*common.ARMS, *common.ENV_ARMS]:
    path = cells / f"{cell_name(env, variant, arm, tag)}.json"
    if not path.exists():
      continue
    rec = json.loads(path.read_text())
    # an arms program's slice of runs, or a cell trained alone (common.run_cell)
    prog = rec.get("one_program") or {"run": rec["name"], "runs": [0, rec["seeds"]]}
    if "behaviour" in rec:
      continue
    run_dir = work / prog["run"]
    if not (run_dir / "policy.json").exists():
      print(f"[behaviour] {path.name}: no policy in {run_dir}; skipped", flush=True)
      continue
    if prog["run"] not in by_run:
      print(f"[behaviour] {run_dir}: {episodes} deterministic episodes per run", flush=True)
      by_run[prog["run"]] = common.run_behaviour(run_dir, episodes=episodes)
    demos = demos or common.demo_behaviour(demo_dir, env)
    full = by_run[prog["run"]]
    lo, hi = prog["runs"]
    length = full["length_mean_per_run"][lo:hi]
    velocity = full["forward_velocity_mean_per_run"][lo:hi]
    rec["behaviour"] = {
        "episodes": full["episodes"], "demos": demos, "demo_dir": demo_dir,
        "return_mean_per_seed": full["return_mean_per_run"][lo:hi],
        "length_mean_per_seed": length, "forward_velocity_mean_per_seed": velocity,
        "length_ratio_per_seed": [x / demos["length_mean"] for x in length],
        "velocity_ratio_per_seed": [v / demos["forward_velocity_mean"] for v in velocity],
    }
    fileio.atomic_write(path, json.dumps(rec, indent=2))


def write_summary(results_root: Path, cells: Path, env: str, variant: str,
                  a: argparse.Namespace) -> dict | None:
  tag = budget_tag(a)
  recs = {arm: cells / f"{cell_name(env, variant, arm, tag)}.json" for arm in common.ARMS}
  if not all(p.exists() for p in recs.values()):
    return None
  ref = cells / f"{cell_name(env, variant, 'sac', tag)}.json"
  same_program = ref.exists()
  if not same_program:   # SAC on the env reward run as its own program (variant sac-env-reward)
    ref = cells / f"{cell_name(env, 'sac-env-reward', 'swil', tag)}.json"
  if ref.exists():
    recs["sac"] = ref
  recs = {arm: json.loads(p.read_text()) for arm, p in recs.items()}
  first = recs["swil"]
  arms = {arm: arm_summary(r) for arm, r in recs.items()}
  s, z, f = (arms[k]["normalized_mean"] for k in ("swil", "zero", "flipped"))
  reference = None
  if "sac" in arms:   # SWIL >= 0.8 x the reference; controls <= 0.40 and < half of SWIL
    r = arms["sac"]["normalized_mean"]
    reference = {"sac_normalized_mean": r, "swil_over_sac": s / r if r > 0 else None,
                 "same_program": same_program, "cell": recs["sac"]["name"],
                 "criteria": {"swil_over_sac_at_least": PASS_REFERENCE,
                              "controls_at_most": PASS_CONTROL,
                              "controls_below_swil_times": 0.5},
                 "passed": bool(r > 0 and s >= PASS_REFERENCE * r and
                                max(z, f) <= PASS_CONTROL and max(z, f) < 0.5 * s)}
  out = {
      "env": env, "variant": variant, "platform": first["platform"], "device": first["device"],
      "versions": first["versions"], "seeds": first["seeds"], "env_steps": first["env_steps"],
      "utd_ratio": first["config"]["utd_ratio"], "num_envs": first["config"]["num_envs"],
      "expert_return": first["expert_return"], "config": first["config"],
      "commits": sorted({r["commit"] for r in recs.values() if r["commit"]}),
      # a cell's own word on where its commit came from (common.git_commit), kept
      **({"commit_notes": notes} if (notes := sorted({r["commit_note"] for r in recs.values()
                                                       if r.get("commit_note")})) else {}),
      "wall_seconds_total": sum(r["wall_seconds"] for r in recs.values()),
      "arms": arms,
      "criteria": {"swil_mean_at_least": PASS_SWIL, "controls_at_most": PASS_CONTROL},
      "passed": bool(s >= PASS_SWIL and z <= PASS_CONTROL and f <= PASS_CONTROL),
      "against_reference": reference,
      "command": first["command"],
  }
  path = summary_path(results_root, env, first["platform"], variant, tag)
  fileio.atomic_write(path, json.dumps(out, indent=2))
  plot_arms(out, path.with_suffix(".png"))
  ref = (f", sac {reference['sac_normalized_mean']:.2f} (passed vs it: {reference['passed']})"
         if reference else "")
  print(f"[summary] {path}: swil {s:.2f}, zero {z:.2f}, flipped {f:.2f}{ref}, "
        f"passed={out['passed']}")
  return out


def plot_arms(summary: dict, png: Path) -> None:
  import matplotlib
  matplotlib.use("Agg")
  import matplotlib.pyplot as plt
  fig, ax = plt.subplots(figsize=(6.4, 4.0))
  for (arm, rec), color in zip(summary["arms"].items(), ("C0", "C3", "C7", "C2")):
    steps = np.array(rec["curve"]["env_steps"])
    norm = np.array(rec["curve"]["normalized_per_seed"])   # [seeds, evals]
    for row in norm:
      ax.plot(steps, row, color=color, alpha=0.35, lw=0.8)
    ax.plot(steps, norm.mean(axis=0), color=color, lw=2,
            label=f"{arm} (final {rec['normalized_mean']:.2f})")
  ax.axhline(PASS_SWIL, color="k", ls="--", lw=0.8)
  ax.axhline(PASS_CONTROL, color="k", ls=":", lw=0.8)
  ax.set_xlabel("env steps per seed")
  ax.set_ylabel("normalized return (eval / demo)")
  ax.set_title(f"{summary['env']} {summary['variant']}: {summary['seeds']} seeds, "
               f"{summary['device']}")
  ax.legend(loc="upper left", fontsize=8)
  fig.tight_layout()
  fig.savefig(png, dpi=110)
  plt.close(fig)


def _pct(x) -> str:
  return "-" if x is None else f"{x:.2f}"


def _last_evals_mean(arm: dict, k: int) -> Optional[float]:
  """An arm's normalized return over its last k evaluations, mean over seeds (its
  "curve": normalized_per_seed [seeds][evals]); None without a curve."""
  per = (arm.get("curve") or {}).get("normalized_per_seed")
  if not per or not per[0]:
    return None
  return float(np.mean([row[-k:] for row in per]))


def seeds_text(n: int, first: int) -> str:
  """'2 seeds', or '2 seeds (2-3)' for a set that does not start at seed 0."""
  return f"{n} seeds" if not first else f"{n} seeds ({first}-{first + n - 1})"


def render_check_table(results_root: Path) -> str:
  """experiments/results/imitation_table.md + .json: one row per check summary that has
  the SAC reference arm (imitation_check_<env>_<platform>*.json): SWIL per seed, mean,
  IQM with its bootstrap 95% CI over seeds, the controls, the reference, and the SWIL
  policies' behaviour beside the demos' (episode length and forward velocity ratios)."""
  rows, out = [], []
  for path in sorted(results_root.glob("imitation_check_*_*.json")):
    s = json.loads(path.read_text())
    arms = s.get("arms", {})
    if "sac" not in arms or "swil" not in arms:
      continue
    sw = arms["swil"]
    per = sw["normalized_per_seed"]
    lo, hi = common.bootstrap_ci(per)
    beh = {arm: (a.get("behaviour") or {}) for arm, a in arms.items()}
    ratio = lambda arm, k: (float(np.mean(beh[arm][k])) if beh[arm].get(k) else None)
    ref = s["against_reference"]
    cfg = s["config"]
    last3 = {arm: _last_evals_mean(a, 3) for arm, a in arms.items()}
    row = {
        "env": s["env"], "variant": s["variant"], "file": path.name,
        "swil_per_seed": per, "swil_mean": sw["normalized_mean"], "swil_iqm": common.iqm(per),
        "swil_iqm_ci95": [lo, hi],
        "zero_mean": arms["zero"]["normalized_mean"],
        "flipped_mean": arms["flipped"]["normalized_mean"],
        "sac_per_seed": arms["sac"]["normalized_per_seed"],
        "sac_mean": arms["sac"]["normalized_mean"],
        "swil_over_sac": ref["swil_over_sac"], "passed_vs_reference": ref["passed"],
        "last3_mean": last3,
        "swil_over_sac_last3": (last3["swil"] / last3["sac"]
                                if last3["swil"] is not None and last3["sac"] else None),
        "reference_same_program": ref.get("same_program", True),
        "length_ratio": {arm: ratio(arm, "length_ratio_per_seed") for arm in arms},
        "velocity_ratio": {arm: ratio(arm, "velocity_ratio_per_seed") for arm in arms},
        "budget": {"env_steps": s["env_steps"], "num_envs": s["num_envs"],
                   "utd_ratio": s["utd_ratio"], "sac_nets": cfg["sac"]["q_hidden"],
                   "seeds": s["seeds"], "first_seed": cfg["seed"],
                   "replay": cfg["buffer_size"], "backend": cfg["env"]["backend"]},
        "device": s["device"], "wall_seconds": s["wall_seconds_total"],
        "commits": s["commits"], "command": s["command"],
    }
    out.append(row)
    lr, vr = row["length_ratio"], row["velocity_ratio"]
    b = row["budget"]
    rows.append(
        f"| {row['env']} | {row['variant']} | {', '.join(f'{x:.2f}' for x in per)} | "
        f"**{row['swil_mean']:.2f}** | "
        f"{row['swil_iqm']:.2f} [{lo:.2f}, {hi:.2f}] | {row['zero_mean']:.2f} | "
        f"{row['flipped_mean']:.2f} | {row['sac_mean']:.2f}"
        f"{'' if row['reference_same_program'] else ' (own program)'} | "
        f"{_pct(row['swil_over_sac'])} | {_pct(last3['swil'])} / {_pct(last3['sac'])} = "
        f"{_pct(row['swil_over_sac_last3'])} | "
        f"{'yes' if ref['passed'] else 'no'} | {_pct(lr.get('swil'))} / {_pct(vr.get('swil'))} | "
        f"{_pct(lr.get('zero'))} / {_pct(vr.get('zero'))} | {_pct(lr.get('sac'))} / "
        f"{_pct(vr.get('sac'))} | {b['env_steps'] // 1000}k, {b['num_envs']} envs, UTD "
        f"{b['utd_ratio']:g}, {'x'.join(map(str, b['sac_nets']))}, replay "
        f"{b['replay'] // 1000}k, {seeds_text(b['seeds'], b['first_seed'])} | "
        f"{row['device']} | {row['wall_seconds']:.0f} | {', '.join(c[:7] for c in row['commits'])} |")
  base_rows = []
  for path in sorted((results_root / "imitation").glob("*_baseline-*_swil_*.json")):
    r = json.loads(path.read_text())
    per = r["normalized_per_seed"]
    lo_b, hi_b = common.bootstrap_ci(per)
    beh = r.get("behaviour") or {}
    lr = float(np.mean(beh["length_ratio_per_seed"])) if beh else None
    vr = float(np.mean(beh["velocity_ratio_per_seed"])) if beh else None
    out.append({"env": r["env"], "algo": r["algo"], "variant": r["variant"],
                "file": path.name, "per_seed": per, "mean": r["normalized_mean"],
                "iqm": common.iqm(per), "iqm_ci95": [lo_b, hi_b], "length_ratio": lr,
                "velocity_ratio": vr, "env_steps": r["env_steps"], "seeds": r["seeds"],
                "device": r["device"], "wall_seconds": r["wall_seconds"],
                "commit": r["commit"], "command": r["command"]})
    base_rows.append(
        f"| {r['env']} | {r['algo']} | {', '.join(f'{x:.2f}' for x in per)} | "
        f"**{r['normalized_mean']:.2f}** | {common.iqm(per):.2f} [{lo_b:.2f}, {hi_b:.2f}] | "
        f"{_pct(lr)} / {_pct(vr)} | {r['env_steps'] // 1000}k, {r['seeds']} seeds | "
        f"{r['device']} | {r['wall_seconds']:.0f} | {(r['commit'] or '')[:7]} |")
  text = "\n".join([
      "# Does SWIL imitate? One env per row, its controls and SAC reference in one program",
      "",
      "Made by `python experiments/imitation_check.py --env ENV` (this table: "
      "`--render-only`). Normalized return = final deterministic eval return / the demos' "
      "return. SWIL variant: the SWIL configuration (VARIANTS; authors-unit-weight is the "
      "check's default). Arms with the same seeds in one program: SWIL, its reward zeroed, "
      "its reward sign-flipped, and SAC on the env's own reward (the reference: what the budget "
      "allows). IQM: interquartile mean over seeds, with a percentile-bootstrap 95% CI "
      "(10k resamples; with 2 seeds it spans the two values). Last 3 evals: SWIL's and "
      "SAC's mean normalized return over their last 3 evaluations (75k steps at the check's "
      "eval interval) and its ratio, a steadier read than one final evaluation. Pass vs the "
      "reference (on the final evaluations): SWIL "
      f">= {PASS_REFERENCE} x SAC and both controls <= {PASS_CONTROL} and below half of "
      "SWIL. Behaviour: the final policies' episode length / forward velocity over "
      "10 deterministic episodes, each as a ratio to the demonstrations' own (1.00 / 1.00: "
      "as long and as fast as the expert; a policy that stands still scores ~1 / ~0 on an "
      "env that does not terminate it).",
      "",
      "| env | SWIL variant | SWIL per seed | SWIL mean | IQM [95% CI] | zero | flipped | "
      "SAC ref | "
      "SWIL / SAC | last 3 evals: SWIL / SAC | pass vs ref | SWIL length / velocity | "
      "zero length / velocity | SAC length / velocity | budget | device | wall s | commit |",
      "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|",
      *rows, "",
      "## Baselines at the same budget",
      "",
      "`python experiments/imitation_check.py --env ENV --variants baseline-ALGO --arms swil`: "
      "the algorithm with this project's defaults at the check's budget (16 envs, UTD 1, "
      "SAC nets 64 x 64; BC: 10k gradient steps), one program per algorithm.",
      "",
      "| env | algo | per seed | mean | IQM [95% CI] | length / velocity | budget | device | "
      "wall s | commit |",
      "|---|---|---|---|---|---|---|---|---|---|",
      *base_rows, ""])
  fileio.atomic_write(results_root / "imitation_table.md", text)
  fileio.atomic_write(results_root / "imitation_table.json", json.dumps(out, indent=2))
  return text


def demo_reward_per_step(cells: Path, env: str) -> Optional[float]:
  """The demos' env reward per step (their return / their mean episode length), from a
  cell of `env` with a behaviour figure; None if no cell has one."""
  for p in sorted(cells.glob(f"{env}_*.json")):
    r = json.loads(p.read_text())
    length = (r.get("behaviour") or {}).get("demos", {}).get("length_mean")
    if length:
      return r["expert_return"] / length
  return None


def render_table(results_root: Path, cells: Path, env: str) -> str:
  per_step = demo_reward_per_step(cells, env)
  demo_r = f"the expert's demos: {per_step:.2f} per step" if per_step is not None else (
      "the demos' per-step reward: no behaviour figure yet")
  lines = [f"# SWIL imitation ablation ({env}, CPU benchmark)", "",
           "Made by `python experiments/imitation_check.py` (see its docstring for the "
           "benchmark). Each row changes one factor of the authors' pipeline "
           "(`--preset authors`) at the cpu preset's sizes and the row's UTD; final normalized return "
           "per seed (eval / demo return), the best eval seen, and the controls where run.", "",
           "`train r/step`: the ground-truth env reward per step of the (stochastic) "
           f"training policy over the last 4k steps ({demo_r}); a "
           "value near it with a low eval return means a gait like the expert's that falls.",
           "",
           "`sac-env-reward` is not imitation: SAC (the authors' SAC settings) on the env's own "
           "reward, same budget, the best this benchmark's budget allows a reward to reach.",
           "",
           "| variant | swil final (per seed) | mean | best eval mean | train r/step | zero | "
           "flipped | steps | UTD | SAC nets | seeds | wall s | device |",
           "|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
  rows = []
  for p in sorted(cells.glob(f"{env}_*.json")):
    r = json.loads(p.read_text())
    arm = r.get("arm")
    if r.get("variant") not in common.VARIANTS or not (arm == "swil" or arm.startswith("x")):
      continue
    rows.append((list(common.VARIANTS).index(r["variant"]), r["config"]["utd_ratio"],
                 r["env_steps"], p, r))
  for _, utd, _, p, r in sorted(rows, key=lambda t: t[:3]):
    s = arm_summary(r)
    ctl = {}
    slug = "_" + arm_slug(r["arm"])
    for arm in ("zero", "flipped"):
      q = p.with_name(p.name.replace(slug, f"_{arm}", 1))
      ctl[arm] = f"{json.loads(q.read_text())['normalized_mean']:.2f}" if q.exists() else "-"
    per = ", ".join(f"{v:.2f}" for v in s["normalized_per_seed"])
    metrics = cells / "runs" / r["name"] / "metrics.jsonl"
    last = json.loads(metrics.read_text().splitlines()[-1]) if metrics.exists() else {}
    train_r = f"{last['train_env_reward']:.2f}" if "train_env_reward" in last else "-"
    label = r["variant"] if r["arm"] == "swil" else f"{r['variant']} {r['arm']}"
    lines.append(f"| {label} | {per} | {s['normalized_mean']:.2f} | "
                 f"{np.mean(s['best_normalized_per_seed']):.2f} | {train_r} | {ctl['zero']} | "
                 f"{ctl['flipped']} | {r['env_steps']} | {utd:g} | "
                 f"{'x'.join(map(str, r['config']['sac']['q_hidden']))} | {r['seeds']} | "
                 f"{r['wall_seconds']:.0f} | {r['device']} |")
  text = "\n".join(lines) + "\n"
  name = "imitation_ablation.md" if env == "hopper" else f"imitation_ablation_{env}.md"
  (results_root / name).write_text(text)
  return text


def main() -> None:
  p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
  p.add_argument("--env", default="hopper")
  p.add_argument("--backend", default="mjx")
  p.add_argument("--variants", default=None,
                 help=f"comma-separated: {', '.join(common.VARIANTS)} (default: the variant "
                      f"the env's preset holds, common.env_variant: {common.CHECK_VARIANT}, "
                      f"the defaults, except "
                      f"{', '.join(f'{e}: {v}' for e, v in common.ENV_PRESET_VARIANTS.items())})")
  p.add_argument("--arms", default="swil,zero,flipped,sac",
                 help="swil, its controls zero and flipped, the reference sac (SAC on the "
                      "env reward), scaled arms x<a>[/<b>]; all in one program")
  p.add_argument("--seeds", type=int, default=2)
  p.add_argument("--seed", type=int, default=0,
                 help="the first seed: the runs are seeds seed .. seed + seeds - 1; a base "
                      "other than 0 tags the cells (-s<seed>)")
  p.add_argument("--steps", type=int, default=None,
                 help="env steps per seed (default: common.ENV_STEPS[env], else 300k)")
  p.add_argument("--utd", type=float, default=common.CHECK_UTD,
                 help="UTD ratio (the check: 1; the cpu preset's 0.25, with --hidden 256 and "
                      "--steps 150000, gives the untagged cells); tags the cells")
  p.add_argument("--num-envs", type=int, default=None,
                 help="parallel envs (default: the cpu preset's 16); tags the cells")
  p.add_argument("--hidden", type=int, default=common.CHECK_HIDDEN,
                 help="SAC's policy and Q nets [H, H] (the check: 64; the config's 256 "
                      "untagged); tags the cells (-hH)")
  p.add_argument("--buffer", type=int, default=None,
                 help="replay capacity in transitions (default: the cpu preset's 100k; "
                      "standard SAC's is 1M); tags the cells (-b<thousands>k)")
  p.add_argument("--eval-every", type=int, default=25_000)
  p.add_argument("--checkpoint-every", type=int, default=0, metavar="STEPS",
                 help="checkpoint each program every STEPS env steps (default 0: none). A "
                      "check stopped by SIGTERM or SIGINT then saves the chunk in flight "
                      "and exits 0, and the same command resumes it (the same numbers as "
                      "a run that was not stopped); tags no cell")
  p.add_argument("--results", default="experiments/results")
  p.add_argument("--work", default="runs/imitation")
  p.add_argument("--render-only", action="store_true",
                 help="no training: behaviour figures of finished runs (from --work), "
                      "summaries and tables")
  p.add_argument("--demos", default=None,
                 help="demo directory in our format (default data/<env>): the run's demos "
                      "and the behaviour figure's reference")
  p.add_argument("--behaviour-episodes", type=int, default=10,
                 help="deterministic episodes per final policy for the behaviour figure "
                      "(0: none)")
  p.add_argument("--one-program", action=argparse.BooleanOptionalAction, default=True,
                 help="run a SWIL variant's arms in one train() call (reward_factors), "
                      "vmapped with the same seeds; other algorithms run arm by arm")
  p.add_argument("--cpu-devices", type=int, default=None,
                 help="on a CPU: split the cores into this many XLA host devices of one "
                      "thread each, the runs sharded over them (swil_jax/cpu_devices.py; "
                      "default: the most cores that divide every program's runs; 1: one "
                      "device on all cores)")
  a = p.parse_args()
  if a.steps is None:
    a.steps = common.ENV_STEPS.get(a.env, common.DEFAULT_STEPS)
  root = Path(a.results)
  cells = root / "imitation"
  variants = (a.variants or common.env_variant(a.env)).split(",")
  for v in variants:
    if v not in common.VARIANTS:
      p.error(f"unknown variant {v!r}; valid: {', '.join(common.VARIANTS)}")
  if a.buffer is not None and a.buffer < 1:
    p.error(f"--buffer must be >= 1 transition, got {a.buffer}")
  if a.checkpoint_every < 0:
    p.error(f"--checkpoint-every must be >= 0 env steps (0: no checkpoints), "
            f"got {a.checkpoint_every}")
  arms = a.arms.split(",")
  for arm in arms:
    try:
      common.arm_factor(arm)
    except ValueError as e:
      p.error(str(e))
  if not a.render_only:   # before jax's backend starts: XLA reads its flags once
    # every program's runs split evenly <=> the device count divides their gcd
    runs = math.gcd(*(a.seeds * (len(arms) if a.one_program
                                 and common.variant_config(a.env, v, "swil", a).algo == "swil" else 1)
                      for v in variants))
    try:
      cpu_devices.use(cpu_devices.devices_for(runs, cpu_devices.cores())
                      if a.cpu_devices is None else a.cpu_devices, runs)
    except ValueError as e:
      p.error(str(e))
  platform = jax.devices()[0].platform
  print(f"devices: {len(jax.devices())} x {jax.devices()[0].device_kind}", flush=True)
  t0 = time.time()
  if not a.render_only:
    for v in variants:
      if a.one_program and common.variant_config(a.env, v, "swil", a).algo == "swil":
        run_arms_program(a.env, v, arms, a, cells, Path(a.work))
        write_summary(root, cells, a.env, v, a)
        render_table(root, cells, a.env)
        continue
      for arm in arms:
        cfg = common.variant_config(a.env, v, arm, a)
        common.run_cell(cell_name(a.env, v, arm, budget_tag(a)), cfg, seeds=a.seeds,
                        results=cells, work=Path(a.work),
                        extra={"variant": v, "arm": arm, "budget": budget_tag(a)})
        write_summary(root, cells, a.env, v, a)
        render_table(root, cells, a.env)
  demo_dir = a.demos or str(demos_lib.DATA_DIR / a.env)
  for v in variants if a.behaviour_episodes > 0 else ():
    add_behaviour(cells, a.env, v, budget_tag(a), Path(a.work), demo_dir, a.behaviour_episodes)
  for v in common.VARIANTS:
    write_summary(root, cells, a.env, v, a)
  print(render_table(root, cells, a.env))
  print(render_check_table(root))
  print(f"total {time.time() - t0:.0f} s on {platform}")


if __name__ == "__main__":
  main()

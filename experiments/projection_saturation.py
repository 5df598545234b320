"""How far SWIL's bounded projection separates replay from demos, per env, against the result.

  python experiments/projection_saturation.py            # the four envs' committed checks
  python experiments/projection_saturation.py --cells halfcheetah_unit-gp-10_swil_utd1-80k-h64

With `disc.bounded` (the default) g ends in a tanh, so each projected sample lies in [-1, 1]
and the sliced W2^2 between the replay's and the demos' projections (`disc_sw2`, per SWIL
update) is at most 4: 4 means g puts every replay sample at one end and every demo at the
other. There tanh' ~ 0 and the atom-replacement reward stops varying with x except for the
few samples between the ends, so it is small on average and spiky (max / std high). The
BCE on logits bounded by 1 cannot go below log(1 + e^-1) = 0.313, and its slope there is
still sigmoid(1) - 1 = -0.27, so nothing stops the push toward the ends.

For each check (experiments/results/imitation_check_<env>_cpu.json) this reads the SWIL
arm's run (experiments/results/imitation/runs/<cell>/metrics.jsonl), and per seed gives the
last quarter's means of disc_sw2, disc_loss, the reward's std and max / std, its correlation
with the env reward, beside the final normalized return of SWIL and of the SAC reference of
the same program; and the early means of that correlation (env steps 0-20k and 20k-40k):
does the reward rank the transitions of one step as their own reward does before the policy
has learned anything? `--cells` adds single cells (variants) of the same env. Writes
experiments/results/projection_saturation_cpu.{json,md,png}: the table, and per env two
panels: disc_sw2 vs env steps (each cell's seeds) with the eval curve on a second axis, and
the reward's correlation with the env reward vs env steps (a running mean over 8 chunks).

`reward_env_corr` is the Pearson correlation, across the envs of one collection step, of the
reward stored for SAC and the env's own reward (learners/offpolicy.py); a run that relabels
its SAC batches (reward.relabel) stores the env reward and logs none.
"""
import argparse
import json
import math
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
RESULTS = ROOT / "experiments" / "results"
BCE_FLOOR = math.log1p(math.exp(-1.0))   # bounded BCE: both classes at their bound
KEYS = ("disc_sw2", "disc_loss", "reward_std", "reward_max", "reward_env_corr")
EARLY = ((0, 20_000), (20_000, 40_000))   # env-step windows of the early correlation
SMOOTH = 8                                # chunks in the plotted correlation's running mean


def _mean(vals: list) -> float:
  return sum(vals) / len(vals) if vals else float("nan")


def last_quarter(rows: list[dict], key: str, seed: int) -> float:
  """Mean over the last quarter of the chunks of `key`'s seed `seed` (nan if not logged)."""
  tail = rows[int(len(rows) * 0.75):]
  return _mean([r[f"{key}_per_seed"][seed] for r in tail if f"{key}_per_seed" in r])


def window_mean(rows: list[dict], key: str, seed: int, lo: int, hi: int) -> float:
  """Mean of `key`'s seed `seed` over the chunks with lo < env_steps <= hi (nan if none)."""
  return _mean([r[f"{key}_per_seed"][seed] for r in rows
                if lo < r["env_steps"] <= hi and f"{key}_per_seed" in r])


def running_mean(xs: list, k: int) -> list:
  """[len(xs)] mean of the last <= k values at each position (None where xs has none)."""
  out = []
  for i in range(len(xs)):
    win = [x for x in xs[max(0, i - k + 1): i + 1] if x is not None]
    out.append(sum(win) / len(win) if win else None)
  return out


def cell_record(results: Path, cell: str, sac: list | None) -> dict:
  """Per-seed saturation figures of one SWIL cell and its final normalized returns."""
  rec = json.loads((results / "imitation" / f"{cell}.json").read_text())
  rows = [json.loads(l) for l in (results / "imitation" / "runs" / cell / "metrics.jsonl")
          .read_text().splitlines() if l.strip()]
  seeds = []
  for s, norm in enumerate(rec["normalized_per_seed"]):
    fig = {k: last_quarter(rows, k, s) for k in KEYS}
    fig["reward_max_over_std"] = fig.pop("reward_max") / fig["reward_std"]
    for lo, hi in EARLY:
      fig[f"reward_env_corr_{lo // 1000}k_{hi // 1000}k"] = window_mean(
          rows, "reward_env_corr", s, lo, hi)
    seeds.append(dict(fig, swil=norm, sac=None if sac is None else sac[s]))
  curve = {"env_steps": [r["env_steps"] for r in rows],
           "disc_sw2_per_seed": [r["disc_sw2_per_seed"] for r in rows],
           "reward_env_corr_per_seed": [r.get("reward_env_corr_per_seed") for r in rows],
           "eval_env_steps": [c["env_steps"] for c in rec["curve"]],
           "eval_normalized_per_seed": [c["normalized_per_seed"] for c in rec["curve"]]}
  # a scaled arm (x10, x1/256: common.arm_factor) is named with its variant
  arm = rec.get("arm")
  variant = rec.get("variant") if arm in (None, "swil") else f"{rec.get('variant')} {arm}"
  return {"cell": cell, "env": rec["env"], "variant": variant,
          "env_steps": rec["env_steps"], "commit": rec.get("commit"), "seeds": seeds,
          "curve": curve}


def collect(results: Path, extra: list[str]) -> list[dict]:
  """Every env's check (imitation_check_<env>_cpu.json, not its tagged variants) with a SWIL
  arm, then the extra cells."""
  recs = []
  for path in sorted(results.glob("imitation_check_*_cpu.json")):
    check = json.loads(path.read_text())
    if "swil" not in check.get("arms", {}):
      continue
    sac = check["arms"].get("sac", {}).get("normalized_per_seed")
    recs.append(dict(cell_record(results, check["arms"]["swil"]["cell"], sac), check=True))
  for cell in extra:
    recs.append(dict(cell_record(results, cell, None), check=False))
  return recs


def render_md(recs: list[dict]) -> str:
  lines = ["# SWIL's bounded projection: how far it separates replay from demos", "",
           "Made by `python experiments/projection_saturation.py` from the committed check runs "
           "(CPU). Per seed, means over the last quarter of training: `disc_sw2` (sliced W2^2 "
           "of replay vs demo projections, at most 4), `disc_loss` (BCE; its floor with "
           f"bounded logits is {BCE_FLOOR:.3f}), the SWIL reward's std and max / std, its "
           "correlation with the env reward; that correlation's mean over env steps 0-20k and 20k-40k; "
           "the final normalized return of SWIL and of SAC on "
           "the env reward in the same program.", "",
           "| env | cell | seed | disc_sw2 | disc_loss | reward std | max / std | corr env r "
           "| corr 0-20k | corr 20-40k | SWIL | SAC | SWIL / SAC |",
           "|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
  fmt = lambda v: "-" if v is None or (isinstance(v, float) and math.isnan(v)) else f"{v:.2f}"
  for r in recs:
    for s, f in enumerate(r["seeds"]):
      ratio = None if not f["sac"] or f["sac"] < 0.05 else f["swil"] / f["sac"]
      lines.append(f"| {r['env']} | {r['variant']}{'' if r['check'] else ' (variant)'} | {s} "
                   f"| {f['disc_sw2']:.2f} | {f['disc_loss']:.3f} | {f['reward_std']:.3f} | "
                   f"{f['reward_max_over_std']:.1f} | {fmt(f['reward_env_corr'])} | "
                   f"{fmt(f['reward_env_corr_0k_20k'])} | {fmt(f['reward_env_corr_20k_40k'])} | "
                   f"{f['swil']:.2f} | {fmt(f['sac'])} | {fmt(ratio)} |")
  return "\n".join(lines) + "\n"


def plot(recs: list[dict], out: Path) -> None:
  import matplotlib
  matplotlib.use("Agg")
  import matplotlib.pyplot as plt
  envs = list(dict.fromkeys(r["env"] for r in recs))
  fig, axes = plt.subplots(2, len(envs), figsize=(4.2 * len(envs), 6.6), squeeze=False)
  for ax, env in zip(axes[1], envs):
    for i, r in enumerate(x for x in recs if x["env"] == env):
      rows = r["curve"]["reward_env_corr_per_seed"]
      seeds = len(r["seeds"])
      for s in range(seeds):
        ys = running_mean([None if row is None else row[s] for row in rows], SMOOTH)
        if any(y is not None for y in ys):
          ax.plot(r["curve"]["env_steps"], [float("nan") if y is None else y for y in ys],
                  color=f"C{i}", lw=1.0, label=r["variant"] if s == 0 else None)
    ax.axhline(0.0, color="k", lw=0.6, ls=":")
    for lo, hi in EARLY:
      ax.axvline(hi, color="grey", lw=0.5, ls="--")
    ax.set_ylim(-0.4, 1.0)
    ax.set_xlabel("env steps per seed")
    ax.set_ylabel(f"corr(SWIL reward, env reward)\n(running mean, {SMOOTH} chunks)")
  for ax, env in zip(axes[0], envs):
    twin = ax.twinx()
    for i, r in enumerate(x for x in recs if x["env"] == env):
      c = f"C{i}"
      sw = list(zip(*r["curve"]["disc_sw2_per_seed"]))
      ev = list(zip(*r["curve"]["eval_normalized_per_seed"]))
      for s in range(len(sw)):
        ax.plot(r["curve"]["env_steps"], sw[s], color=c, lw=1.2,
                label=r["variant"] if s == 0 else None)
        twin.plot(r["curve"]["eval_env_steps"], ev[s], color=c, lw=0.8, ls="--")
    ax.axhline(4.0, color="k", lw=0.6, ls=":")
    ax.set_ylim(0, 4.1)
    ax.set_title(env)
    ax.set_xlabel("env steps per seed")
    ax.set_ylabel("disc_sw2 (solid; max 4)")
    twin.set_ylabel("SWIL eval / demo return (dashed)")
    ax.legend(fontsize=7, loc="lower right")
  fig.tight_layout()
  fig.savefig(out, dpi=110)


def main() -> None:
  p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
  p.add_argument("--cells", default="", help="comma-separated extra SWIL cells to add")
  p.add_argument("--results", default=str(RESULTS))
  a = p.parse_args()
  results = Path(a.results)
  recs = collect(results, [c for c in a.cells.split(",") if c])
  stem = results / "projection_saturation_cpu"
  stem.with_suffix(".json").write_text(json.dumps(
      {"bce_floor": BCE_FLOOR, "cells": recs,
       "command": "python experiments/projection_saturation.py"
                  + (f" --cells {a.cells}" if a.cells else "")}, indent=1))
  md = render_md(recs)
  stem.with_suffix(".md").write_text(md)
  plot(recs, stem.with_suffix(".png"))
  print(md)


if __name__ == "__main__":
  main()

"""Our SAC side by side with Brax's SAC: eval return vs env steps at identical settings.

  python experiments/bench_sac_vs_brax.py --env halfcheetah --impl ours
  python experiments/bench_sac_vs_brax.py --env halfcheetah --impl brax --seed 1
  python experiments/bench_sac_vs_brax.py --render-only          # the figure and table
  python experiments/bench_sac_vs_brax.py --env humanoid --impl ours --set num_envs=128 \
      --set max_replay_size=100000                # one shared setting changed for both

Both learners train on the env's own reward (MJX backend, episodes of 1000 steps) with the
settings they share set equal (`SHARED`, with an env's own changes in `ENV_SHARED` and a
call's in `--set KEY=VALUE`): envs, SAC updates per env step, batch, learning
rates, network widths, replay size, prefill, discount, tau, running observation
normalization, the evaluation (deterministic policy, `--eval-episodes` episodes, every
`steps / (num_evals - 1)` env steps). What each keeps of its own (the differences this
benchmark measures):

  ours : `swil_jax.train` with algo "sac" (swil_jax/sac.py): the actor and temperature step
         on every `policy_delay`-th update, target entropy -target_entropy_scale x A, a
         prefill of uniform random actions (prefill_actions), flax's lecun_normal init, log
         std squashed into [-5, 2] (sac.policy_std). `--variant` picks a row of `VARIANTS`
         (its SAC and prefill fields on top of SHARED).
  brax : `brax.training.agents.sac.train` through `common.train_expert` (the trainer of
         experiments/train_expert.py, and
         `swil_jax.brax_compat`): every update steps the actor and temperature (alpha lr
         fixed at 3e-4 inside Brax), target entropy -A/2, a prefill by the initial policy,
         lecun_uniform init, softplus std + 0.001, truncated transitions left out of the
         critic loss.

A learner setting is swept by `--set` (both impls, e.g. num_envs, max_replay_size,
grad_updates_per_step for the UTD, batch_size, learning_rate, normalize_observations) and by
`--variant` (ours only: critic layer norm, the critic's lr, the target entropy): an entry made
with settings other than its env's is keyed `ENV/IMPL[/VARIANT]@KEY=VALUE,...`, and the table
pairs ours with brax at the same settings.

One call trains one (env, impl, variant, settings) entry: all `--seeds` seeds in one vmapped program
for ours (`--cpu-devices` splits them over the cores as host devices), one seed for brax
(run the seeds as separate processes, e.g. side by side, one core each with
`--one-thread`). Each entry is merged into experiments/results/bench_sac_vs_brax_<platform>
.json (curves per seed, wall time, the full settings, device and versions), and the figure
bench_sac_vs_brax_<platform>.png is redrawn from it: one panel per env, eval return /
the demos' return vs env steps, each implementation's seeds and mean, with CleanRL's
published HalfCheetah SAC as a reference line. The table printed (and written as .md) gives
ours / brax at each shared eval step (brax's curve interpolated at ours' steps).
"""
import argparse
import dataclasses
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any, Optional

ROOT = Path(__file__).resolve().parent.parent
RESULTS = ROOT / "experiments" / "results"
STEM = "bench_sac_vs_brax"
# The benchmark's envs (one figure panel each, in this order) and their default env steps.
DEFAULT_STEPS = {"hopper": 30_000, "walker2d": 50_000, "halfcheetah": 50_000, "ant": 50_000,
                 "humanoid": 1_000_000}
ENVS = tuple(DEFAULT_STEPS)

# The settings both learners share (Brax's names; ours are mapped in `our_config`).
SHARED = dict(num_envs=16, grad_updates_per_step=16, batch_size=256, learning_rate=3e-4,
              hidden=256, max_replay_size=100_000, min_replay_size=2048, discounting=0.99,
              tau=0.005, reward_scaling=1.0, normalize_observations=True)
# An env's own changes to SHARED. humanoid: the learner of its env preset (16 envs, UTD 1, the
# 1M replay: swil_jax/presets.py) on raw observations, at which our SAC learns humanoid; with
# running normalization both SACs reach less there (../docs/imitation_check.md, "humanoid").
ENV_SHARED: dict[str, dict[str, Any]] = {
    "humanoid": {"max_replay_size": 1_000_000, "normalize_observations": False}}
# Our SAC's own choices on top of SHARED: "defaults" keeps swil_jax.config.SACConfig's.
VARIANTS: dict[str, dict[str, Any]] = {
    "defaults": {},
    "policy-delay-1": {"policy_delay": 1},
    "policy-delay-1-entropy-0.5": {"policy_delay": 1, "target_entropy_scale": 0.5},
    # Brax's std (softplus(raw) + 0.001: 0.69 at raw 0, against 0.22 for ours), alone and
    # with Brax's every-update actor step
    "softplus-std": {"policy_std": "softplus"},
    "policy-delay-1-softplus-std": {"policy_delay": 1, "policy_std": "softplus"},
    # Brax's prefill, by the initial policy (ours: uniform actions), with Brax's std
    "policy-prefill-softplus-std": {"prefill_actions": "policy", "policy_std": "softplus"},
    # the learner settings swept on humanoid and ant: LayerNorm in the critics (MuJoCo
    # Playground's SAC), the critic's lr of our SACConfig and the imitation check (1e-3),
    # half the target entropy (Brax's -A/2)
    "q-layer-norm": {"q_layer_norm": True},
    "q-lr-1e-3": {"q_lr": 1e-3},
    "target-entropy-0.5": {"target_entropy_scale": 0.5},
}
# VARIANTS' keys that are TrainConfig fields; the others are SACConfig's.
TOP_LEVEL = ("prefill_actions",)
# CleanRL's published sac_continuous_action.py on gym HalfCheetah-v2 (mean of 3 seeds, the
# stochastic policy's training return): read off the learning-curve figure of CleanRL's docs
# (docs/rl-algorithms/sac/HalfCheetah-v2.png, about +-100; its 1M point matches the docs
# table's 10310.37 +- 1873.21). Drawn on the halfcheetah panel over the demos' return; gym's
# HalfCheetah and Brax's MJX halfcheetah are different simulations of the same model.
CLEANRL_HALFCHEETAH: list[tuple[int, float]] = [
    (10_000, -170.0), (20_000, 470.0), (30_000, 1680.0), (40_000, 2700.0), (50_000, 3460.0),
    (75_000, 4630.0), (100_000, 5430.0), (125_000, 5840.0), (150_000, 5140.0),
    (175_000, 6530.0), (200_000, 6780.0), (250_000, 7360.0), (300_000, 7920.0)]


def _common():
  """experiments/common.py, imported late: it imports jax, whose backend must start after
  main() has set the XLA flags."""
  if __package__:   # python -m experiments.bench_sac_vs_brax, or imported from the package
    from . import common
  else:             # python experiments/bench_sac_vs_brax.py: its folder comes first
    import common
  return common


def parse(argv: Optional[list[str]] = None) -> argparse.Namespace:
  p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
  p.add_argument("--env", choices=ENVS)
  p.add_argument("--impl", choices=("ours", "brax"))
  p.add_argument("--variant", default="defaults", choices=tuple(VARIANTS),
                 help="ours only: which of our SAC's own settings (VARIANTS)")
  p.add_argument("--steps", type=int, default=None, help="env steps (default: DEFAULT_STEPS)")
  p.add_argument("--set", dest="sets", action="append", default=[], metavar="KEY=VALUE",
                 help="change one of the settings both learners share (SHARED's keys; the "
                      "value read as JSON: --set num_envs=128 --set normalize_observations="
                      "true); repeatable")
  p.add_argument("--seeds", type=int, default=2, help="ours: seeds vmapped in one program")
  p.add_argument("--seed", type=int, default=0, help="brax: the one seed of this call")
  p.add_argument("--num-evals", type=int, default=6, help="evals including the one at step 0")
  p.add_argument("--eval-episodes", type=int, default=16)
  p.add_argument("--cpu-devices", type=int, default=1,
                 help="ours on a CPU: the cores as this many host devices (seeds split)")
  p.add_argument("--one-thread", action="store_true",
                 help="XLA on one CPU thread (two brax seeds side by side)")
  p.add_argument("--results", default=str(RESULTS))
  p.add_argument("--render-only", action="store_true")
  p.add_argument("--merge", nargs="+", default=(), metavar="JSON",
                 help="merge the entries of these result files (e.g. one per process of a "
                      "GPU call) into the results file, then render")
  args = p.parse_args(argv)
  if args.merge:
    args.render_only = True
  if not args.render_only:
    if args.env is None or args.impl is None:
      p.error("--env and --impl are required unless --render-only")
    if args.impl == "brax" and args.variant != "defaults":
      p.error("--variant is for --impl ours (Brax's SAC has no variants here)")
    if args.num_evals < 2:
      p.error(f"--num-evals must be >= 2, got {args.num_evals}")
    if args.impl == "ours" and args.seeds % args.cpu_devices:
      p.error(f"--cpu-devices {args.cpu_devices} must divide --seeds {args.seeds}")
    try:
      args.settings = parse_sets(args.sets)
    except ValueError as e:
      p.error(str(e))
  return args


def parse_sets(sets: list[str]) -> dict[str, Any]:
  """`--set KEY=VALUE` strings as {key: value}: keys of SHARED, values JSON of the type of
  SHARED's (an int where SHARED has an int, a float also from an int, a bool)."""
  out: dict[str, Any] = {}
  for item in sets:
    key, eq, raw = item.partition("=")
    if not eq or key not in SHARED:
      raise ValueError(f"--set {item!r}: expected KEY=VALUE with KEY one of "
                       f"{', '.join(sorted(SHARED))}")
    try:
      value = json.loads(raw)
    except json.JSONDecodeError:
      raise ValueError(f"--set {item!r}: {raw!r} is not a JSON value") from None
    want = type(SHARED[key])
    if want is float and type(value) is int:
      value = float(value)
    if type(value) is not want or (want is not bool and value <= 0):
      kind = "true or false" if want is bool else f"a positive {want.__name__}"
      raise ValueError(f"--set {item!r}: {key} takes {kind} (SHARED: {json.dumps(SHARED[key])})")
    out[key] = value
  return out


def shared_for(env: str, settings: dict[str, Any]) -> dict[str, Any]:
  """The settings both learners use on `env`: SHARED < ENV_SHARED[env] < `settings`."""
  return {**SHARED, **ENV_SHARED.get(env, {}), **settings}


def settings_tag(env: str, settings: dict[str, Any]) -> str:
  """The entry key's suffix for settings other than the env's own ("" for none)."""
  base = shared_for(env, {})
  diff = {k: v for k, v in sorted(settings.items()) if base[k] != v}
  return "@" + ",".join(f"{k}={json.dumps(v)}" for k, v in diff.items()) if diff else ""


def eval_every(steps: int, num_evals: int, s: dict[str, Any]) -> int:
  """Env steps between evals after the prefill: Brax's epoch (SACPreset.steps_per_epoch),
  so that both learners evaluate at the same env steps (`s`: shared_for's settings)."""
  prefill = -(-s["min_replay_size"] // s["num_envs"]) * s["num_envs"]
  per = (num_evals - 1) * s["num_envs"]
  return -(-(steps - prefill) // per) * s["num_envs"]


def our_config(env: str, steps: int, args: argparse.Namespace):
  """Our TrainConfig with shared_for's settings and VARIANTS[args.variant] on top."""
  from swil_jax.config import EnvConfig, SACConfig, TrainConfig
  s = shared_for(env, args.settings)
  width = (s["hidden"],) * 2
  sac = SACConfig(policy_lr=s["learning_rate"], q_lr=s["learning_rate"],
                  alpha_lr=3e-4, discount=s["discounting"], tau=s["tau"],
                  batch_size=s["batch_size"], policy_hidden=width, q_hidden=width,
                  normalize_observations=s["normalize_observations"])
  # SHARED["reward_scaling"] is 1: our env reward enters unscaled (reward.scale 1, the default).
  change = dict(VARIANTS[args.variant])
  top = {k: change.pop(k) for k in TOP_LEVEL if k in change}
  sac = dataclasses.replace(sac, **change)
  every = eval_every(steps, args.num_evals, s)
  return TrainConfig(**top,
      env=EnvConfig(name=env, backend="mjx", episode_length=1000), sac=sac, algo="sac",
      num_envs=s["num_envs"], utd_ratio=s["grad_updates_per_step"] / s["num_envs"],
      total_steps=steps, learning_starts=s["min_replay_size"],
      buffer_size=s["max_replay_size"], eval_every=every, log_every=every,
      eval_episodes=args.eval_episodes, checkpoint_every=0, seed=0)


def run_ours(env: str, steps: int, args: argparse.Namespace) -> dict:
  from swil_jax import train as train_lib
  cfg = our_config(env, steps, args)
  t0 = time.monotonic()
  result = train_lib.train(cfg, seeds=args.seeds, progress=True)
  wall = time.monotonic() - t0
  curve = [{"env_steps": int(m["env_steps"]), "eval_return": m["eval_return_per_seed"],
            "train_episode_length": m.get("train_episode_length_per_seed"),
            "train_termination_rate": m.get("train_termination_rate_per_seed")}
           for m in result.metrics if "eval_return_per_seed" in m]
  return {"seeds": list(range(args.seeds)), "curve": curve, "wall_s": round(wall, 1),
          "config": dataclasses.asdict(cfg)}


def brax_preset(env: str, steps: int, args: argparse.Namespace):
  s = shared_for(env, args.settings)
  return _common().SACPreset(
      num_timesteps=steps, num_evals=args.num_evals, num_envs=s["num_envs"],
      batch_size=s["batch_size"], grad_updates_per_step=s["grad_updates_per_step"],
      discounting=s["discounting"], learning_rate=s["learning_rate"],
      reward_scaling=s["reward_scaling"], max_replay_size=s["max_replay_size"],
      min_replay_size=s["min_replay_size"], tau=s["tau"],
      normalize_observations=s["normalize_observations"], num_eval_envs=args.eval_episodes,
      hidden_layer_sizes=(s["hidden"],) * 2, source=f"{STEM}.SHARED")


def run_brax(env: str, steps: int, args: argparse.Namespace) -> dict:
  preset = brax_preset(env, steps, args)
  t0 = time.monotonic()
  with tempfile.TemporaryDirectory() as tmp:
    record = _common().train_expert(env, "sac", preset, tmp, seed=args.seed, preset_kind="bench")
    curve = json.loads((Path(tmp) / "curve.json").read_text())
  wall = time.monotonic() - t0
  return {"seeds": [args.seed],
          "curve": [{"env_steps": p["env_steps"], "eval_return": [p["eval_return"]],
                     "eval_episode_length": [p["eval_episode_length"]]} for p in curve],
          "wall_s": round(wall, 1), "config": dataclasses.asdict(preset),
          "status": record["status"]}


def demo_return(env: str) -> float:
  """The return of the first demo in data/<env>: the normalizer of the imitation check
  (one demonstration, TrainConfig.num_demos = 1)."""
  from swil_jax import demos as demos_lib
  return float(demos_lib.load_demos(str(ROOT / "data" / env)).episode_returns[0])


def entry_key(env: str, impl: str, variant: str, settings: Optional[dict] = None) -> str:
  return (f"{env}/{impl}" + ("" if impl == "brax" else f"/{variant}")
          + settings_tag(env, settings or {}))


def split_key(key: str) -> tuple[str, str, Optional[str], str]:
  """entry_key's parts: (env, impl, variant or None for brax, settings tag)."""
  name, at, tag = key.partition("@")
  parts = name.split("/")
  return parts[0], parts[1], parts[2] if len(parts) > 2 else None, at + tag


def load(path: Path) -> dict:
  return json.loads(path.read_text()) if path.exists() else {"entries": {}}


def merge_entry(path: Path, key: str, entry: dict) -> dict:
  """Adds `entry` under `key` (brax seeds are appended to an entry of the same settings)."""
  from swil_jax import fileio
  data = load(path)
  old = data["entries"].get(key)
  same = old is not None and json.loads(json.dumps(old["config"])) == json.loads(
      json.dumps(entry["config"]))   # compared as stored (tuples are lists in the file)
  if split_key(key)[1] == "brax" and same and not set(old["seeds"]) & set(entry["seeds"]):
    by_step = {p["env_steps"]: p for p in old["curve"]}
    for p in entry["curve"]:
      q = by_step.setdefault(p["env_steps"], {"env_steps": p["env_steps"]})
      for k, v in p.items():
        if k != "env_steps":
          q[k] = q.get(k, []) + v
    entry = dict(old, seeds=old["seeds"] + entry["seeds"],
                 curve=[by_step[s] for s in sorted(by_step)],
                 wall_s=old["wall_s"] + entry["wall_s"], runs=old.get("runs", []) + entry["runs"])
  data["entries"][key] = entry
  data["shared"] = SHARED
  data["env_shared"] = ENV_SHARED
  path.parent.mkdir(parents=True, exist_ok=True)
  fileio.atomic_write(path, json.dumps(data, indent=1))
  return data


def mean_curve(entry: dict, norm: float) -> tuple[list[int], list[float]]:
  """Env steps and the mean over seeds of the normalized eval return (points where every
  seed has a value)."""
  xs, ys = [], []
  for p in entry["curve"]:
    vals = [v for v in p["eval_return"] if v is not None]
    if len(vals) == len(entry["seeds"]):
      xs.append(p["env_steps"])
      ys.append(sum(vals) / len(vals) / norm)
  return xs, ys


def interp(xs: list[int], ys: list[float], x: float) -> Optional[float]:
  if not xs or x < xs[0] or x > xs[-1]:
    return None
  for (x0, y0), (x1, y1) in zip(zip(xs, ys), zip(xs[1:], ys[1:])):
    if x0 <= x <= x1:
      return y0 if x1 == x0 else y0 + (y1 - y0) * (x - x0) / (x1 - x0)
  return ys[-1]


def table(data: dict) -> str:
  """ours / brax at each of ours' eval steps (brax interpolated), per env, settings and
  variant: each of ours' entries beside brax's entry of the same env and settings."""
  rows = ["| env | settings | ours variant | env steps | ours (per seed) | "
          "brax (per seed, interp.) | ours / brax |", "|---|---|---|---|---|---|---|"]
  keys = sorted(data["entries"], key=lambda k: (ENVS.index(split_key(k)[0]), split_key(k)[3],
                                                 list(VARIANTS).index(split_key(k)[2])
                                                 if split_key(k)[2] in VARIANTS else -1))
  for key in keys:
    env, impl, variant, tag = split_key(key)
    brax = data["entries"].get(f"{env}/brax{tag}")
    if impl != "ours" or brax is None:
      continue
    ours = data["entries"][key]
    norm = data["demo_return"][env]
    bx, by = mean_curve(brax, norm)
    per_seed_b = [[p["env_steps"], [v / norm for v in p["eval_return"]]] for p in brax["curve"]]
    for p in ours["curve"]:
      x = p["env_steps"]
      o = [v / norm for v in p["eval_return"]]
      b = interp(bx, by, x)
      bs = [interp([q[0] for q in per_seed_b], [q[1][i] for q in per_seed_b], x)
            for i in range(len(brax["seeds"]))] if b is not None else []
      om = sum(o) / len(o)
      ratio = f"{om / b:.2f}" if b is not None and b > 0.02 else "-"
      rows.append(f"| {env} | {tag[1:] or 'shared'} | {variant} | {x} | "
                  f"{om:.2f} ({', '.join(f'{v:.2f}' for v in o)})"
                  f" | {'-' if b is None else f'{b:.2f}'} "
                  f"({', '.join('-' if v is None else f'{v:.2f}' for v in bs)}) | {ratio} |")
  return "\n".join(rows)


def figure(data: dict, path: Path) -> None:
  try:
    import matplotlib
  except ImportError:   # a machine without matplotlib (the GPU box): the JSON is the result
    print("matplotlib missing: no figure")
    return
  matplotlib.use("Agg")
  import matplotlib.pyplot as plt
  envs = [e for e in ENVS if any(k.startswith(e + "/") for k in data["entries"])]
  if not envs:
    return
  fig, axes = plt.subplots(1, len(envs), figsize=(4.2 * len(envs), 3.4), squeeze=False)
  colors = {"brax": "k", "defaults": "tab:red", "policy-delay-1": "tab:blue",
            "policy-delay-1-entropy-0.5": "tab:green", "softplus-std": "tab:purple",
            "policy-delay-1-softplus-std": "tab:orange",
            "policy-prefill-softplus-std": "tab:brown", "q-layer-norm": "tab:cyan",
            "q-lr-1e-3": "tab:olive", "target-entropy-0.5": "tab:pink"}
  styles = ["-", "--", "-.", ":"]
  for ax, env in zip(axes[0], envs):
    norm = data["demo_return"][env]
    tags = sorted({split_key(k)[3] for k in data["entries"] if split_key(k)[0] == env})
    for key, entry in sorted(data["entries"].items()):
      _, impl, variant, tag = split_key(key)
      if split_key(key)[0] != env:
        continue
      label = ("brax" if impl == "brax" else f"ours {variant}") + (f" {tag[1:]}" if tag else "")
      color = colors.get("brax" if impl == "brax" else variant, "tab:gray")
      style = styles[tags.index(tag) % len(styles)]
      for i in range(len(entry["seeds"])):
        pts = [(p["env_steps"], p["eval_return"][i]) for p in entry["curve"]
               if i < len(p["eval_return"]) and p["eval_return"][i] is not None]
        ax.plot([a for a, _ in pts], [b / norm for _, b in pts], color=color, ls=style,
                alpha=0.3, lw=0.8)
      xs, ys = mean_curve(entry, norm)
      ax.plot(xs, ys, color=color, ls=style, lw=2, label=label)
    if env == "halfcheetah" and CLEANRL_HALFCHEETAH:
      last = max(p["env_steps"] for k, e in data["entries"].items() if split_key(k)[0] == env
                 for p in e["curve"])
      ref = [(a, b) for a, b in CLEANRL_HALFCHEETAH if a <= last * 1.05]
      ax.plot([a for a, _ in ref], [b / norm for _, b in ref], "k:", lw=1.5,
              label="CleanRL SAC (gym, published)")
    ax.set_title(env)
    ax.set_xlabel("env steps")
    ax.grid(alpha=0.3)
  axes[0][0].set_ylabel("eval return / demos' return")
  axes[0][-1].legend(fontsize=7)
  fig.tight_layout()
  fig.savefig(path, dpi=110)
  plt.close(fig)


def render(results: Path, platform: str) -> str:
  from swil_jax import fileio
  path = results / f"{STEM}_{platform}.json"
  data = load(path)
  data["demo_return"] = {env: demo_return(env) for env in ENVS}
  fileio.atomic_write(path, json.dumps(data, indent=1))
  text = table(data)
  (results / f"{STEM}_{platform}.md").write_text(
      f"Eval return / the demos' return; rendered by `python experiments/{STEM}.py "
      f"--render-only` from {path.name}.\n\n{text}\n")
  figure(data, results / f"{STEM}_{platform}.png")
  return text


def main(argv: Optional[list[str]] = None) -> int:
  args = parse(argv)
  if args.one_thread:
    from swil_jax import cpu_devices
    os.environ["XLA_FLAGS"] = f"{os.environ.get('XLA_FLAGS', '')} {cpu_devices.ONE_THREAD_FLAG}"
  if not args.render_only and args.impl == "ours" and args.cpu_devices > 1:
    from swil_jax import cpu_devices
    cpu_devices.use(args.cpu_devices, args.seeds)
  import jax
  common = _common()
  results = Path(args.results)
  platform = jax.devices()[0].platform
  if args.merge:
    platforms = set()
    for other in map(Path, args.merge):
      data = load(other)
      platforms.add(other.stem.rsplit("_", 1)[1])
      for key, entry in data["entries"].items():
        merge_entry(results / f"{STEM}_{other.stem.rsplit('_', 1)[1]}.json", key, entry)
    for plat in sorted(platforms):
      print(render(results, plat))
    return 0
  if not args.render_only:
    steps = args.steps or DEFAULT_STEPS[args.env]
    t0 = time.monotonic()
    origin = common.provenance()   # the commit the code was loaded from, before training
    if subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=ROOT,
                      capture_output=True, text=True).stdout.strip():
      origin["uncommitted_changes"] = True
    entry = (run_ours if args.impl == "ours" else run_brax)(args.env, steps, args)
    entry["settings"] = shared_for(args.env, args.settings)
    entry["runs"] = [{"command": " ".join(["python", *sys.argv]),
                      "wall_s": round(time.monotonic() - t0, 1), **origin}]
    merge_entry(results / f"{STEM}_{platform}.json",
                entry_key(args.env, args.impl, args.variant, args.settings), entry)
  print(render(results, platform))
  return 0


if __name__ == "__main__":
  sys.exit(main())

"""Where the imitation check's chunk spends its time: timed sub-programs of one chunk, per env
and per SAC width, with their matmul FLOPs against this machine's GEMM peak.

  python experiments/profile_step.py                       # hopper, the check's config
  python experiments/profile_step.py --env walker2d --arms 4 --iters 120
  python experiments/profile_step.py --env halfcheetah,ant --widths 64,128,256 --iters 6 \
      --repeats 2 --only physics,collect,sac,disc,chunk,evaluate

Builds the imitation check's config (`common.check_config`: imitation_check.py's defaults,
MJX, 16 envs, UTD 1, batch 256, SAC nets 64 x 64, the arms vmapped in one program with the
same seeds), merges `--override` into it and, with `--widths`, sets both SAC nets to (w, w)
on top (sac.policy_hidden, sac.q_hidden). It times, each as one jitted, vmapped
(runs = arms x seeds) `lax.scan`, on the same state:

  physics    : policy sample + env step of the E envs (rollout.step, auto-reset)
  collect    : physics + the imitation reward of the fresh transitions + replay insert
  sac        : the G = E * UTD SAC updates of one iteration (replay sample + update)
  disc       : the projection-net updates of one period (every update_every env steps)
  iteration  : collect + sac (the learner's own iteration)
  chunk      : the learner's compiled chunk (periods of iterations + disc updates)
  evaluate   : one evaluation (eval_episodes deterministic episodes per run)

Envs and widths. `--env` takes a comma-separated list; each env's env, demos, reward and
initial state (pipeline init with its prefill) are built once, at the first width. A later
width re-initialises only the SAC state at that width (params, optimizer states; the
observation normalizer and step count are the first width's) on the same env, replay and
reward state. physics, collect and disc are timed once per env, at the first width, and
recorded under `programs_once` with that width: disc reads no SAC net, and the policy sample
of physics and collect is one forward pass of E observations, small beside the env step.
sac, iteration, chunk and evaluate are timed at every width.

FLOPs. Each timed program's FLOPs are its matmuls: every dot_general of its jaxpr
(common.jaxpr_dots, 2 x output size x contracted size each, scan lengths multiplied in).
Elementwise ops, reductions, gathers, scatters and sorts are not counted; a while loop's
body counts once (MJX's solver loops run more iterations: an undercount) and both branches
of a cond count (an overcount where one runs). `gflops` is that count over the best run
time; `fraction_of_gemm_peak` is `gflops` over `gemm_peak_gflops`, the best float32
`jnp.dot` of square n x n matrices (`--gemm-sizes`, jitted, warm, best of `--gemm-repeats`
calls, 2 n^3 / t) measured in the same process before and after the programs. The figures
count matmul work only: a program of mostly other ops (MJX's physics, the evaluation) shows
a small fraction whatever its speed; the SAC updates are mostly matmuls.

`--own-dots`: the bound of "the same matmuls" for the whole chunk: every dot_general of the
compiled chunk (physics, reward, replay, SAC and projection-net updates), read from its
jaxpr with shapes, contractions and execution counts (common.jaxpr_dots), run
alone in one program (common.dots_alone_program), the two timed interleaved
`--repeats` times (best of each); `chunk_over_own_dots` is the chunk's time over theirs. A
while loop's body is counted once (MJX's solver loops run more iterations), which
undercounts the dots and so overstates the ratio.

Each sub-program is compiled first (compile time reported), then run `--repeats`
times; the figure is the best time per env step of one run (all runs together / runs).
Shares (physics, collect, sac, disc, chunk and evaluate timed) are of the chunk's time per
env step; the evaluation is amortised over eval_every env steps. The check's wall time per
env step is chunk + evaluation per env step (the runs timed together, 4 arms x 2 seeds by
default with --widths or several envs): `check_wall_estimate_s` at the check's budget,
`check_wall_s_per_100k_env_steps`, the env steps per seed that fit `--budget-h` after the
fixed cost (init + chunk and evaluation compiles), and the same per 100k env steps at other
UTDs (`--utds`: the chunk's SAC share, sac / chunk capped at 1,
scaled by the ratio of SAC updates per iteration, the rest of the chunk unchanged).

Writes experiments/results/profile_step_<env>_<platform>[<tag>][_only-<programs>].json for one
env without --widths; otherwise one JSON for the invocation,
profile_step_<env1>-<env2>..._<platform>_widths-<w1>-<w2>...[<tag>][_only-<programs>].json,
holding per env its setup and `programs_once` and per width its config changes from the
check's, programs and estimates (rewritten after each width, `complete` false until the
last); both with device, versions, commit and command.
"""
import argparse
import dataclasses
import json
import time
from pathlib import Path
from typing import Any, Optional

import jax
import jax.numpy as jnp

from swil_jax import config, fileio, rollout
from swil_jax import demos as demos_lib
from swil_jax.learners import offpolicy
from swil_jax.pipeline import RunInit
from swil_jax import algorithms

if __package__:   # python -m experiments.<script>, or imported as experiments.<script>
  from . import common
else:             # python experiments/<script>.py: Python imports from its folder first
  import common

# The sub-programs in the order they are timed; WIDTH_FREE: those timed once per env.
PROGRAMS = ("physics", "collect", "sac", "iteration", "disc", "chunk", "evaluate")
WIDTH_FREE = ("physics", "collect", "disc")
FLOP_COUNTING = (
    "matmuls only: every dot_general of the program's jaxpr (common.jaxpr_dots), "
    "2 x output size x contracted size, scan lengths multiplied in; elementwise ops, "
    "reductions, gathers, scatters and sorts are not counted; a while loop's body counts "
    "once (MJX's solver loops run more: an undercount), both branches of a cond count; "
    "gflop is per call of all runs, gflops = gflop / run_s (best run), "
    "fraction_of_gemm_peak = gflops / gemm_peak_gflops")


def versions() -> dict:
  import importlib.metadata as md
  return {k: md.version(k) for k in ("jax", "jaxlib", "brax", "mujoco", "mujoco-mjx", "flax",
                                      "optax")}


def timed(fn, *args, repeats: int) -> tuple[dict, Any, list[dict]]:
  """Jitted fn(*args) compiled, then run `repeats` times: ({compile_s, run_s (best), gflop,
  gflops, dot_notes}, the compiled program, its dots (common.jaxpr_dots))."""
  t0 = time.perf_counter()
  traced = fn.trace(*args)
  compiled = traced.lower().compile()
  compile_s = time.perf_counter() - t0
  best = float("inf")
  for _ in range(repeats):
    t0 = time.perf_counter()
    jax.block_until_ready(compiled(*args))
    best = min(best, time.perf_counter() - t0)
  dots, notes = common.jaxpr_dots(traced.jaxpr)
  gflop = sum(common.dot_flops(d) * d["count"] for d in dots) / 1e9
  return ({"compile_s": compile_s, "run_s": best, "gflop": gflop, "gflops": gflop / best,
           "dot_notes": notes}, compiled, dots)


def gemm_peak(sizes: list[int], repeats: int) -> dict:
  """Best float32 jnp.dot of n x n matrices per n: {n: {best_s, gflops = 2 n^3 / best_s}}."""
  out = {}
  for n in sizes:
    k1, k2 = jax.random.split(jax.random.key(n))
    x = jax.random.normal(k1, (n, n), jnp.float32)
    y = jax.random.normal(k2, (n, n), jnp.float32)
    f = jax.jit(jnp.dot).lower(x, y).compile()
    f(x, y).block_until_ready()
    best = min(common.wall_seconds(lambda: f(x, y).block_until_ready())
               for _ in range(repeats))
    out[str(n)] = {"best_s": best, "gflops": 2 * n ** 3 / best / 1e9}
    print(f"gemm      n={n:5d}  {best * 1e3:8.2f} ms  {2 * n ** 3 / best / 1e9:7.1f} GFLOP/s",
          flush=True)
  return out


def config_changes(base: dict, other: dict, prefix: str = "") -> dict:
  """The fields of `other` (a config as a nested dict) that differ from `base`, by dotted
  name."""
  out = {}
  for k, v in other.items():
    b = base.get(k)
    if isinstance(v, dict) and isinstance(b, dict):
      out.update(config_changes(b, v, f"{prefix}{k}."))
    elif v != b:
      out[prefix + k] = v
  return out


def with_width(cfg: config.TrainConfig, width: Optional[int]) -> config.TrainConfig:
  """`cfg` with both SAC nets (w, w); None: `cfg` unchanged."""
  if width is None:
    return cfg
  return config.config_from_dict(config.merge(
      dataclasses.asdict(cfg), {"sac": {"policy_hidden": [width] * 2,
                                        "q_hidden": [width] * 2}}))


@dataclasses.dataclass
class EnvSetup:
  """What one env's programs share across widths."""
  name: str
  cfg: config.TrainConfig   # the check's config + --override, before the width
  env: Any
  obs_size: int
  action_size: int
  expert: Any
  imit: Any
  run_init: RunInit
  eval_keys: jax.Array
  step_keys: jax.Array


def setup_env(name: str, a, arms: int) -> EnvSetup:
  cfg = common.check_config(name)
  cfg = config.config_from_dict(config.merge(dataclasses.asdict(cfg), json.loads(a.override)))
  env = rollout.make_env(cfg.env)
  obs_size, action_size = rollout.obs_size(env), rollout.action_size(env)
  expert = demos_lib.load_expert(cfg, obs_size, action_size).transitions
  imit = algorithms.make_reward(cfg.algo, cfg, obs_size, action_size)
  train_keys, eval_keys = common.train.seed_keys(cfg.seed, a.seeds)
  keys = jnp.concatenate([train_keys] * arms)
  factors = common.arm_cycle_factors(arms)
  run_init = RunInit(keys, jnp.repeat(jnp.asarray(factors), a.seeds), jnp.zeros(arms * a.seeds))
  return EnvSetup(name=name, cfg=cfg, env=env, obs_size=obs_size, action_size=action_size,
                  expert=expert, imit=imit, run_init=run_init,
                  eval_keys=jnp.concatenate([eval_keys] * arms),
                  step_keys=jax.vmap(lambda k: jax.random.fold_in(k, 7))(keys))


def initial_state(s: EnvSetup, cfg: config.TrainConfig, like=None):
  """(state, seconds): the pipeline's init of every run at cfg; with `like` (a state at
  another SAC width), `like` with only its SAC state re-initialised at cfg.sac (the init's
  own SAC key; the normalizer and step count kept)."""
  t0 = time.perf_counter()
  if like is None:
    pipe = offpolicy.make_train(cfg, s.env, s.env, s.imit)
    state = jax.jit(jax.vmap(pipe.init, in_axes=(0, None)))(s.run_init, s.expert)
  else:
    nets = offpolicy.sac_lib.make_networks(s.obs_size, s.action_size, cfg.sac)

    def reinit(st, keys):
      fresh = jax.vmap(lambda k: offpolicy.sac_lib.init(nets, jax.random.split(k, 5)[1],
                                                        cfg.sac))(keys)
      return st.replace(sac=fresh.replace(normalizer=st.sac.normalizer, steps=st.sac.steps))
    state = jax.jit(reinit)(like, s.run_init.key)
  state = jax.block_until_ready(state)
  return state, time.perf_counter() - t0


def profile_width(s: EnvSetup, cfg: config.TrainConfig, state, names: list[str], a,
                  label: str) -> dict:
  """Times `names` (PROGRAMS order) of cfg's pipeline on `state`: {"programs": {name:
  record}, "sizes", "chunk_own_dots" (with --own-dots)}."""
  runs = s.run_init.key.shape[0]
  pipe = offpolicy.make_train(cfg, s.env, s.env, s.imit)
  st = pipe.stages
  sizes = offpolicy.make_sizes(cfg, s.imit.uses_updates)
  it, e = a.iters, sizes.num_envs
  nets = offpolicy.sac_lib.make_networks(s.obs_size, s.action_size, cfg.sac)
  periods = max(1, it // sizes.iters_per_period)

  def scan_of(body):
    def run(st_, k):
      return jax.lax.scan(body, st_, jax.random.split(k, it))
    return jax.jit(jax.vmap(run))

  def physics(st_, k):
    action = offpolicy.sac_lib.act(nets, st_.sac, st_.env_state.obs, k, deterministic=False)
    env_state, fresh = rollout.step(s.env, st_.env_state, action)
    return st_.replace(env_state=env_state), fresh.reward

  def chunk_program():
    short = dataclasses.replace(cfg, log_every=periods * sizes.iters_per_period * e)
    cpipe = offpolicy.make_train(short, s.env, s.env, s.imit)
    n = offpolicy.make_sizes(short, s.imit.uses_updates).chunk_env_steps
    return jax.jit(jax.vmap(cpipe.chunk, in_axes=(0, None))), (state, s.expert), n

  # name -> () -> (jitted program, its arguments, env steps per run of one call)
  builders = {
      "physics": lambda: (scan_of(physics), (state, s.step_keys), it * e),
      "collect": lambda: (scan_of(lambda x, k: (st.collect(x, k, False)[0], None)),
                          (state, s.step_keys), it * e),
      "sac": lambda: (scan_of(lambda x, k: st.sac_updates(x, k)), (state, s.step_keys), it * e),
      "iteration": lambda: (scan_of(lambda x, k: st.iteration(x.replace(key=k), None)),
                            (state, s.step_keys), it * e),
      "disc": lambda: (jax.jit(jax.vmap(lambda x, k: jax.lax.scan(
          lambda c, kk: st.disc_updates(c, s.expert, kk), x, jax.random.split(k, periods)))),
                       (state, s.step_keys), periods * sizes.iters_per_period * e),
      "chunk": chunk_program,
      "evaluate": lambda: (jax.jit(jax.vmap(pipe.evaluate)), (state, s.eval_keys), None),
  }
  out = {"sizes": dataclasses.asdict(sizes), "programs": {}}
  for name in names:
    fn, args, n = builders[name]()
    repeats = max(1, a.repeats - 1) if name == "evaluate" else a.repeats
    rec, compiled, dots = timed(fn, *args, repeats=repeats)
    best = rec["run_s"]
    if n is None:   # the evaluation: amortised over eval_every env steps
      rec["amortised_env_steps_per_run"] = cfg.eval_every
      rec["episode_env_steps_per_run"] = cfg.eval_episodes * -(
          -cfg.env.episode_length // cfg.env.action_repeat)
      print(f"{label} {name:10s} compile {rec['compile_s']:6.1f}s  {best:7.3f}s per evaluation"
            f"  {rec['gflops']:7.2f} GFLOP/s", flush=True)
    else:
      rec.update({"env_steps_per_run": n, "us_per_env_step": best / n * 1e6,
                  "env_steps_per_s_all_runs": n * runs / best,
                  "flop_per_env_step_per_run": rec["gflop"] * 1e9 / (n * runs)})
      print(f"{label} {name:10s} compile {rec['compile_s']:6.1f}s  {best:7.3f}s for {n} env "
            f"steps x {runs} runs -> {n * runs / best:8.0f} env steps/s (all runs)  "
            f"{rec['gflops']:7.2f} GFLOP/s", flush=True)
    out["programs"][name] = rec
    if name == "chunk" and a.own_dots:
      out["chunk_own_dots"] = own_dots(compiled, args, dots, rec["dot_notes"], a.repeats,
                                       label)
    del compiled
  return out


def own_dots(run_chunk, args, dots: list[dict], notes: list[str], repeats: int,
             label: str) -> dict:
  """The chunk and its own dots alone, timed interleaved (a shared machine)."""
  run_dots = common.dots_alone_program(dots)
  times = {"chunk": [], "own_dots": []}
  for _ in range(repeats):
    times["chunk"].append(common.wall_seconds(lambda: jax.block_until_ready(run_chunk(*args))))
    times["own_dots"].append(common.wall_seconds(run_dots))
  c_s, d_s = min(times["chunk"]), min(times["own_dots"])
  gflop = sum(common.dot_flops(d) * d["count"] for d in dots) / 1e9
  print(f"{label} own dots  {len(dots)} distinct, {gflop:.2f} GFLOP: alone {d_s:.3f}s "
        f"({gflop / d_s:.1f} GFLOP/s); the chunk {c_s:.3f}s = {c_s / d_s:.2f}x, interleaved, "
        f"best of {repeats} (counted once in: {notes})", flush=True)
  return {"distinct": len(dots), "executions": sum(d["count"] for d in dots),
          "gflop": gflop, "times_s": times, "alone_best_s": d_s,
          "alone_gflops": gflop / d_s, "chunk_best_s": c_s,
          "chunk_gflops": gflop / c_s, "chunk_over_own_dots": c_s / d_s,
          "not_counted_exactly": notes, "dots": dots}


def estimates(progs: dict, cfg: config.TrainConfig, sizes: dict, fixed_s: float, a) -> dict:
  """Seconds per env step of each program, shares of chunk + evaluation (all programs
  timed) and the check's wall-time estimates (chunk and evaluate timed)."""
  if "chunk" not in progs or "evaluate" not in progs:
    return {}
  per = {k: v["run_s"] / v["env_steps_per_run"] for k, v in progs.items()
         if "env_steps_per_run" in v}
  per["evaluate"] = progs["evaluate"]["run_s"] / cfg.eval_every
  total = per["chunk"] + per["evaluate"]
  out: dict = {"seconds_per_env_step_all_runs": per}
  if all(k in per for k in ("physics", "collect", "sac", "disc")):
    out["share_of_chunk_plus_eval"] = {
        "physics": per["physics"] / total,
        "reward_and_insert": (per["collect"] - per["physics"]) / total,
        "sac_updates": per["sac"] / total,
        "disc_updates": per["disc"] / total,
        "evaluation": per["evaluate"] / total,
        "rest (chunk - collect - sac - disc)": (per["chunk"] - per["collect"] - per["sac"]
                                                - per["disc"]) / total,
    }
  out["check_wall_estimate_s"] = total * cfg.total_steps
  out["check_wall_s_per_100k_env_steps"] = total * 100_000
  budget_s = a.budget_h * 3600
  out["fixed_s_estimate"] = fixed_s
  out["env_steps_per_seed_in_budget"] = {"budget_h": a.budget_h,
                                         "env_steps": max(0.0, budget_s - fixed_s) / total}
  if "sac" in per:
    g0 = sizes["sac_updates_per_iter"]
    sac_share = min(1.0, per["sac"] / per["chunk"])   # of the chunk
    by_utd = {}
    for u in (float(x) for x in a.utds.split(",")):
      g = max(1, round(sizes["num_envs"] * u))
      by_utd[str(u)] = (per["chunk"] * (1 - sac_share + sac_share * g / g0)
                        + per["evaluate"]) * 100_000
    out["check_wall_s_per_100k_env_steps_by_utd"] = by_utd
  return out


def main() -> None:
  p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
  p.add_argument("--env", default="hopper", help="an env or a comma-separated list")
  p.add_argument("--widths", default=None,
                 help="comma-separated SAC widths w (nets (w, w)); given: one JSON of every "
                      "env and width")
  p.add_argument("--arms", type=int, default=None,
                 help="arms vmapped (factors 1, 0, -1, 1...); default 3, with --widths or "
                      "several envs 4 (the check's)")
  p.add_argument("--seeds", type=int, default=2)
  p.add_argument("--iters", type=int, default=60,
                 help="iterations (E env steps each) per timed sub-program")
  p.add_argument("--repeats", type=int, default=3)
  p.add_argument("--only", default=None,
                 help=f"comma-separated sub-programs to time (default all: {','.join(PROGRAMS)})")
  p.add_argument("--override", default="{}",
                 help='JSON dict merged into the config, e.g. \'{"buffer_size": 10000}\'')
  p.add_argument("--own-dots", action="store_true",
                 help="also time the chunk's own dot_generals alone (see above)")
  p.add_argument("--gemm-sizes", default="512,1024,2048")
  p.add_argument("--gemm-repeats", type=int, default=5)
  p.add_argument("--budget-h", type=float, default=2.5,
                 help="wall-time budget of the check for env_steps_per_seed_in_budget")
  p.add_argument("--utds", default="0.25,0.5,1,2",
                 help="UTDs of check_wall_s_per_100k_env_steps_by_utd")
  p.add_argument("--tag", default="", help="suffix of the JSON name (e.g. a variant)")
  p.add_argument("--results", default="experiments/results")
  a = p.parse_args()
  envs = a.env.split(",")
  multi = a.widths is not None or len(envs) > 1
  widths: list[Optional[int]] = ([int(w) for w in a.widths.split(",")] if a.widths
                                 else [common.CHECK_HIDDEN] if multi else [None])
  arms = a.arms if a.arms is not None else (4 if multi else 3)
  only = a.only.split(",") if a.only else None
  if only and set(only) - set(PROGRAMS):
    p.error(f"unknown --only {sorted(set(only) - set(PROGRAMS))}; valid: {', '.join(PROGRAMS)}")
  selected = [n for n in PROGRAMS if not only or n in only]
  gemm_sizes = [int(n) for n in a.gemm_sizes.split(",")]
  gemm = {"dtype": "float32", "repeats": a.gemm_repeats,
          "before": gemm_peak(gemm_sizes, a.gemm_repeats)}

  def write(complete: bool) -> None:
    """The JSON of what has been timed so far, fractions against the best GEMM so far."""
    peak = max(v["gflops"] for when in ("before", "after") for v in gemm.get(when, {}).values())
    for rec in records:
      rec["fraction_of_gemm_peak"] = rec["gflops"] / peak
    meta = {"gemm_peak_gflops": peak, "gemm": gemm, "flop_counting": FLOP_COUNTING,
            "reward_factors": common.arm_cycle_factors(arms)}
    if multi:
      out = {"envs": envs, "widths": widths, "complete": complete, "runs": arms * a.seeds,
             "arms": arms, "seeds": a.seeds, "iters": a.iters, "repeats": a.repeats,
             "only": only, "override": json.loads(a.override),
             "width_free_programs": list(WIDTH_FREE), **meta, "results": results}
      stem = (f"profile_step_{'-'.join(envs)}_{jax.devices()[0].platform}"
              f"_widths-{'-'.join(str(w) for w in widths)}")
    else:   # one env, the config's own width: the single-env layout
      r, wr = results[envs[0]], results[envs[0]]["widths"][str(None)]
      programs = {**r["programs_once"]["programs"], **wr["programs"]}
      out = {"env": envs[0], "runs": arms * a.seeds, "arms": arms, "seeds": a.seeds,
             "iters": a.iters, "sizes": wr["sizes"], "init_seconds": r["init_seconds"],
             "programs": {k: programs[k] for k in PROGRAMS if k in programs},
             **{k: v for k, v in wr.items()
                if k not in ("config_changes", "sizes", "programs")},
             "only": only, "config": dataclasses.asdict(setups[envs[0]].cfg), **meta}
      stem = f"profile_step_{envs[0]}_{jax.devices()[0].platform}"
    out.update(common.provenance())
    out["versions"].update(versions())
    suffix = "_only-" + a.only.replace(",", "-") if a.only else ""
    path = Path(a.results) / f"{stem}{a.tag}{suffix}.json"
    path.parent.mkdir(parents=True, exist_ok=True)
    fileio.atomic_write(path, json.dumps(out, indent=2))
    print(f"wrote {path}{'' if complete else ' (so far)'}", flush=True)

  results: dict = {}
  setups: dict = {}
  records: list[dict] = []   # every program record, for fraction_of_gemm_peak
  for name in envs:
    t0 = time.perf_counter()
    s = setups[name] = setup_env(name, a, arms)
    check = dataclasses.asdict(common.check_config(name))
    env_out: dict = {"setup_seconds": time.perf_counter() - t0, "init_seconds": None,
                     "programs_once": {"timed_at_width": widths[0], "programs": {}},
                     "widths": {}, "check_config": check}
    state0, w0 = None, widths[0]
    for w in widths:
      cfg = with_width(s.cfg, w)
      label = f"{name}/{w if w is not None else 'cfg'}"
      state, init_s = initial_state(s, cfg, like=state0)
      if state0 is None:
        state0 = state
        env_out["init_seconds"] = init_s
        print(f"{label} init {init_s:.1f}s", flush=True)
        names = selected
      else:
        names = [n for n in selected if n not in WIDTH_FREE]
      res = profile_width(s, cfg, state, names, a, label)
      wout: dict = {"config_changes": config_changes(check, dataclasses.asdict(cfg)),
                    "sizes": res["sizes"]}
      if w != w0:
        wout["sac_reinit_seconds"] = init_s
      if w == w0:
        env_out["programs_once"]["programs"] = {k: v for k, v in res["programs"].items()
                                                if k in WIDTH_FREE}
      wout["programs"] = {k: v for k, v in res["programs"].items() if k not in WIDTH_FREE}
      records.extend(res["programs"].values())
      if "chunk_own_dots" in res:
        wout["chunk_own_dots"] = res["chunk_own_dots"]
      progs = {**env_out["programs_once"]["programs"], **wout["programs"]}
      fixed = env_out["init_seconds"] + sum(progs[k]["compile_s"] for k in ("chunk", "evaluate")
                                            if k in progs)
      wout.update(estimates(progs, cfg, res["sizes"], fixed, a))
      for k, v in wout.get("share_of_chunk_plus_eval", {}).items():
        print(f"  {label} {k:40s} {100 * v:5.1f} %")
      if "check_wall_s_per_100k_env_steps" in wout:
        print(f"  {label} ~{wout['check_wall_s_per_100k_env_steps']:.0f} s per 100k env steps; "
              f"the check's {cfg.total_steps} steps ~{wout['check_wall_estimate_s']:.0f} s; "
              f"{wout['env_steps_per_seed_in_budget']['env_steps']:.0f} env steps in "
              f"{a.budget_h} h", flush=True)
      env_out["widths"][str(w)] = wout
      results[name] = env_out
      del state
      if multi:   # a run cut short keeps what it timed
        write(complete=False)
    del state0

  gemm["after"] = gemm_peak(gemm_sizes, a.gemm_repeats)
  write(complete=True)


if __name__ == "__main__":
  main()

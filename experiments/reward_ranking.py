"""What does SWIL's reward pay, per kind of behaviour? The demos, a standing and a falling policy.

  python experiments/reward_ranking.py --run RUN_DIR        # humanoid: a run with arms
  python experiments/reward_ranking.py --run RUN_DIR --variants defaults-potential-std-nf

Under fall terminations SAC learns to survive only if the reward on the transitions the
policy itself visits is positive and large against the entropy term alpha |H| (a per-step
cost with the target entropy -|A|), and if it ranks a policy that stays up above one that
falls. This measures both without a learner in the loop. The transitions of several
behaviours are collected on the training env (auto-reset, `--envs` x `--steps`, the final
deterministic policies of `--run`'s runs, grouped by `--groups`, plus uniform random
actions); their pool stands in for a replay that holds a policy's history. For each
SWIL configuration of `--variants` (experiments/common.py: VARIANTS, at the env's check
config with `--hidden`-wide SAC nets; SWIL's own projection net as configured) the
reward's state is trained as SWIL trains it (`--updates` projection-net updates, each
on a pool batch vs a demo batch, then fresh atoms from the pool and the demos), and the
reward SAC's relabelled batches would get is read on every group's transitions and on the
demos': its mean, its spread (std), the fraction > 0, and the last update's metrics
(sw2_atoms: the slice's separation). Each group's falls (steps per episode end in the
`--steps` window, termination rate) and forward speed (the obs entry
rollout.FORWARD_VELOCITY_OBS_INDEX names) say what its behaviour is.

Writes experiments/results/reward_ranking_<env>_<platform>.json (device, versions,
config, command).
"""
import argparse
import json
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from swil_jax import demos as demos_lib
from swil_jax import policy as policy_lib
from swil_jax import rollout
from swil_jax import sac as sac_lib
from swil_jax.rewards import swil
from swil_jax.types import Transition

if __package__:   # python -m experiments.<script>, or imported as experiments.<script>
  from . import common
else:             # python experiments/<script>.py
  import common

ROOT = Path(__file__).resolve().parent.parent
RESULTS = ROOT / "experiments" / "results"
VARIANTS = ("authors-unit-weight-relabel-spectral-norm", "defaults-unbounded-std-nf",
            "defaults-potential-nf", "defaults-potential-std-nf")


def make_collect(env, nets, num_envs: int, steps: int):
  """A jitted (policy state or None, key) -> [T * E] transitions of the policy's
  deterministic actions (None: uniform random actions) on the training env `env`
  (auto-reset); one program per kind, reused for every policy."""
  size = rollout.action_size(env)

  def run(st, key):
    k_reset, k_act = jax.random.split(key)
    state = rollout.reset(env, k_reset, num_envs)

    def body(es, k):
      a = (jax.random.uniform(k, (num_envs, size), minval=-1.0, maxval=1.0) if st is None
           else sac_lib.act(nets, st, es.obs, None, deterministic=True))
      return rollout.step(env, es, a)

    _, ts = jax.lax.scan(body, state, jax.random.split(k_act, steps))
    return jax.tree.map(lambda v: v.reshape((-1,) + v.shape[2:]), ts)
  return jax.jit(run)


def behaviour(t: Transition, velocity_index: int) -> dict:
  """Steps per episode end (None if no episode ended in the window), the termination
  (fall) rate per step, forward speed and env reward per step."""
  ends = float(jnp.sum(jnp.maximum(t.termination, t.truncation)))
  return {"transitions": int(t.reward.shape[0]),
          "steps_per_episode_end": float(t.reward.shape[0] / ends) if ends else None,
          "termination_rate": float(jnp.mean(t.termination)),
          "forward_velocity": float(jnp.mean(t.observation[:, velocity_index])),
          "env_reward_per_step": float(jnp.mean(t.reward))}


def rank(cfg, groups: dict[str, Transition], demo: Transition, *, updates: int,
         seed: int) -> dict:
  """SWIL of `cfg` trained `updates` times on the pooled groups vs the demos; per group
  (and "demos") the reward's mean, std and fraction > 0, and the last update's metrics."""
  obs_size, action_size = demo.observation.shape[-1], demo.action.shape[-1]
  imit = swil.make_swil(cfg, obs_size, action_size)
  pool = jax.tree.map(lambda *v: jnp.concatenate(v), *groups.values())
  key, k_init = jax.random.split(jax.random.key(seed))
  state = imit.init(k_init, demo)
  b = imit.update_batch_size
  take = lambda t, k: jax.tree.map(lambda v: v[jax.random.randint(k, (b,), 0, v.shape[0])], t)

  def one(state, k):
    k_p, k_d, k_u = jax.random.split(k, 3)
    return imit.update(state, take(pool, k_p), take(demo, k_d), k_u, None)

  state, ms = jax.jit(lambda s, ks: jax.lax.scan(one, s, ks))(
      state, jax.random.split(key, updates))
  read = jax.jit(lambda s, t: imit.reward(s, t, None))
  out = {"updates": updates, "last_update": {k: float(v[-1]) for k, v in ms.items()}}
  for name, t in {**groups, "demos": demo}.items():
    r = np.asarray(read(state, t))
    out[name] = {"mean": float(r.mean()), "std": float(r.std()),
                 "positive_fraction": float((r > 0).mean())}
  return out


def main() -> None:
  p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
  p.add_argument("--run", required=True,
                 help="a finished run directory (policy/ + policy.json) whose runs' final "
                      "policies are the behaviours; an arms program's runs a * S + j")
  p.add_argument("--groups", default="swil:0,1;falling:2,3;standing:4,5",
                 help="NAME:RUN,RUN;... the run indices of each group (default: the "
                      "imitation check's swil, zero, sac arms of 2 seeds)")
  p.add_argument("--variants", default=",".join(VARIANTS))
  p.add_argument("--updates", type=int, default=1000,
                 help="projection-net updates (SWIL makes one every disc.update_every = 100 "
                      "env steps: 1000 is its count at 100k env steps)")
  p.add_argument("--envs", type=int, default=16)
  p.add_argument("--steps", type=int, default=250)
  p.add_argument("--hidden", type=int, default=256)
  p.add_argument("--seed", type=int, default=0)
  p.add_argument("--results", default=str(RESULTS))
  a = p.parse_args()
  groups_spec = {}
  for part in a.groups.split(";"):
    name, _, idx = part.partition(":")
    groups_spec[name] = [int(i) for i in idx.split(",")]
  variants = a.variants.split(",")
  for v in variants:
    if v not in common.VARIANTS:
      p.error(f"unknown variant {v!r}; valid: {', '.join(common.VARIANTS)}")
  t0 = time.time()
  states, nets, info = policy_lib.load_policies(a.run)
  bad = [i for ix in groups_spec.values() for i in ix if not 0 <= i < info.seeds]
  if bad:
    p.error(f"--groups names runs {bad}; {a.run} holds runs 0-{info.seeds - 1}")
  env_name = info.env.name
  env = rollout.make_env(info.env)
  vel = rollout.FORWARD_VELOCITY_OBS_INDEX[env_name]
  key = jax.random.key(a.seed)
  collect = make_collect(env, nets, a.envs, a.steps)
  groups: dict[str, Transition] = {}
  for gi, (name, idx) in enumerate(groups_spec.items()):
    parts = [collect(jax.tree.map(lambda x, i=i: x[i], states),
                     jax.random.fold_in(key, 100 * gi + i)) for i in idx]
    groups[name] = jax.tree.map(lambda *v: jnp.concatenate(v), *parts)
  groups["random"] = collect(None, jax.random.fold_in(key, 999))
  demo_dir = str(demos_lib.DATA_DIR / env_name)
  # the check's budget fields that variant_config reads (only the reward's fields matter here)
  budget = argparse.Namespace(backend=info.env.backend, steps=100_000, eval_every=50_000,
                              seed=a.seed, utd=1.0, num_envs=a.envs, hidden=a.hidden)
  configs = {v: common.variant_config(env_name, v, "swil", budget) for v in variants}
  expert = demos_lib.load_expert(configs[variants[0]], info.obs_size, info.action_size)
  demo = jax.tree.map(jnp.asarray, expert.transitions)
  out = {"env": env_name, "run": str(a.run), "groups": groups_spec,
         "behaviour": {name: behaviour(t, vel) for name, t in {**groups, "demos": demo}.items()},
         "variants": {}}
  for v, cfg in configs.items():
    out["variants"][v] = rank(cfg, groups, demo, updates=a.updates, seed=a.seed)
    row = out["variants"][v]
    print(v, " ".join(f"{g}={row[g]['mean']:.3g}" for g in (*groups, "demos")), flush=True)
  out.update(common.provenance(), device_info=common.device_info(), demos=demo_dir,
             config={"updates": a.updates, "envs": a.envs, "steps": a.steps,
                     "hidden": a.hidden, "seed": a.seed},
             wall_seconds=time.time() - t0)
  path = Path(a.results) / f"reward_ranking_{env_name}_{jax.devices()[0].platform}.json"
  path.write_text(json.dumps(out, indent=1) + "\n")
  print(json.dumps(out["behaviour"], indent=1))
  print(f"wrote {path} ({out['wall_seconds']:.0f} s)")


if __name__ == "__main__":
  main()

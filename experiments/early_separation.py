"""Does what separates a fresh policy's transitions from the demos rank them by progress?

  python experiments/early_separation.py                     # ant, halfcheetah, hopper, walker2d
  python experiments/early_separation.py --envs halfcheetah --steps 500

SWIL's reward in its first updates comes from a projection g trained to tell the replay (at
first, the transitions of uniform random actions: the prefill) from the demos. If the
direction along which g separates the two does not vary with the env's reward among the
replay's transitions, the reward ranks them without regard to progress until the policy has
moved by other means (the entropy bonus). The training logs show the symptom
(`reward_env_corr`, experiments/projection_saturation.py); this measures its cause on
transitions without a learner in the loop.

Per env: E envs x T steps of uniform random actions on the training env (MJX, auto-reset;
swil_jax.rollout), and the committed demos (data/<env>), both as SWIL's features (`sa`:
[s_t, a_t]). Then, over the random transitions:
  - per feature j: the demos' standardized mean difference d_j = (mu_demo - mu_rand) / sd_rand
    and the feature's correlation with the env reward;
  - the Fisher direction w = (C_rand + C_demo + 1e-3 I)^-1 (mu_demo - mu_rand) on features
    standardized by the random transitions' std: corr(w . x, r_env);
  - SWIL's reward with the check's config of --variant (common.check_config; the default
    `authors-unit-weight`: g a 128 x 128 tanh MLP, one bounded slice, BCE, Adam 3e-4, batch
    256, no spectral norm; eq. (5) with unit atom weights and the right neighbour rule,
    n = 256 atoms) after U of its updates on random vs demo batches, U in
    --updates (SWIL makes one every `disc.update_every` = 100 env steps, so 200 updates is
    its state at 20k env steps): corr(g(x), r_env), the sign taken so that + means "more
    expert-like", and corr(reward, r_env) of the reward SAC would store; the same state read
    with the nearest-atom rule (the paper's), the transport form (smooth in x) and the
    Kantorovich potential (reward.form);
each correlation pooled over all random transitions, and as the training metric computes it
(across the E envs of one step, averaged over steps). Writes
experiments/results/early_separation_cpu.json (device, versions, config, command).
"""
import argparse
import dataclasses
import json
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from swil_jax import config, demos as demos_lib, rollout
from swil_jax.learners import offpolicy
from swil_jax.rewards import projection, spaces

if __package__:   # python -m experiments.<script>, or imported as experiments.<script>
  from . import common
else:             # python experiments/<script>.py
  import common

ROOT = Path(__file__).resolve().parent.parent
RESULTS = ROOT / "experiments" / "results"
# the locomotion envs but humanoid (its MJX step costs ~10x: add it with --envs)
ENVS = tuple(e for e in common.ENVS if e != "humanoid")
READ_AS = {"nearest": {"rule": "nearest"}, "transport": {"form": "transport"},
           "potential": {"form": "potential"}}


def random_transitions(env_name: str, num_envs: int, steps: int, seed: int):
  """[T, E] transitions of uniform random actions on the MJX training env (auto-reset)."""
  env = rollout.make_env(config.EnvConfig(name=env_name))
  size = rollout.action_size(env)
  k_reset, k_act = jax.random.split(jax.random.PRNGKey(seed))
  state = rollout.reset(env, k_reset, num_envs)

  def body(st, k):
    a = jax.random.uniform(k, (num_envs, size), minval=-1.0, maxval=1.0)
    st, t = rollout.step(env, st, a)
    return st, t

  _, ts = jax.jit(lambda s: jax.lax.scan(body, s, jax.random.split(k_act, steps)))(state)
  return jax.tree.map(np.asarray, ts)


def across_env_corr(x: np.ndarray, y: np.ndarray) -> float:
  """Mean over steps of the training metric `reward_env_corr`'s correlation across the envs
  of one step (offpolicy.across_env_corr) of x [T, E] and y [T, E]."""
  return float(jnp.mean(jax.vmap(offpolicy.across_env_corr)(jnp.asarray(x), jnp.asarray(y))))


def pooled_corr(x: np.ndarray, y: np.ndarray) -> float:
  return float(np.corrcoef(x.ravel(), y.ravel())[0, 1])


def train_swil(env: str, variant: str, ts, demo, updates: list[int], seed: int
               ) -> dict[int, dict]:
  """SWIL's own reward (rewards/swil.py, with the check's config of `variant`:
  common.check_config)
  after each count in `updates` of its `update` (one projection-net step on a random
  replay batch of the random transitions ts [T, E] vs a demo batch, then fresh atoms from
  the updated net), read on every random transition: {u: {"g": [T*E] g's output, the sign
  taken so that + = expert-like, "reward": [T*E] the reward SAC would store}}."""
  from swil_jax.rewards import swil
  from swil_jax.types import Transition
  cfg = common.check_config(env, variant)
  flat = jax.tree.map(lambda v: jnp.asarray(v.reshape((-1,) + v.shape[2:])), ts)
  dm = Transition(observation=jnp.asarray(demo.observations),
                  action=jnp.asarray(demo.actions), reward=jnp.asarray(demo.rewards),
                  next_observation=jnp.asarray(demo.next_observations),
                  termination=jnp.asarray(demo.terminations),
                  truncation=jnp.asarray(demo.truncations))
  imit = swil.make_swil(cfg, flat.observation.shape[-1], flat.action.shape[-1])
  key = jax.random.PRNGKey(seed)
  key, k_init = jax.random.split(key)
  state = imit.init(k_init, dm)
  b = imit.update_batch_size
  take = lambda t, k: jax.tree.map(lambda v: v[jax.random.randint(k, (b,), 0, v.shape[0])], t)

  @jax.jit
  def one(state, k):
    k_r, k_d, k_u = jax.random.split(k, 3)
    state, _ = imit.update(state, take(flat, k_r), take(dm, k_d), k_u, None)
    return state

  # the same state read by other reward rules: eq. (5) with the nearest atom (the paper's
  # rule), the transport form -(x - e_rank(x))^2 (smooth in x) and the Kantorovich potential
  others = {name: swil.make_swil(dataclasses.replace(cfg, reward=dataclasses.replace(
      cfg.reward, **change)), flat.observation.shape[-1], flat.action.shape[-1])
      for name, change in READ_AS.items()}

  nets = projection.make_nets(cfg.disc)
  feats = lambda t: swil.features(t, cfg.reward.space, cfg.reward.absorbing)

  @jax.jit
  def read(state):
    g = projection.apply(nets, state.disc.variables, feats(flat))
    gd = projection.apply(nets, state.disc.variables, feats(dm))
    sign = jnp.where(jnp.mean(gd) > jnp.mean(g), 1.0, -1.0)
    return sign * g[:, 0], imit.reward(state, flat, None), {
        name: o.reward(state, flat, None) for name, o in others.items()}

  out, done = {}, 0
  for u in sorted(updates):
    for k in jax.random.split(jax.random.fold_in(key, u), u - done):
      state = one(state, k)
    done = u
    g, r, rs = read(state)
    out[u] = {"g": np.asarray(g), "reward": np.asarray(r),
              **{f"reward_{k}": np.asarray(v) for k, v in rs.items()}}
  return out


def env_record(env: str, a: argparse.Namespace) -> dict:
  ts = random_transitions(env, a.num_envs, a.steps, a.seed)
  demo = demos_lib.load_demos(str(demos_lib.DATA_DIR / env), env_name=env)
  feat = lambda o, act: np.asarray(spaces.features(jnp.asarray(o), jnp.asarray(act), None,
                                                   None, "sa"))
  x = feat(ts.observation, ts.action)                        # [T, E, F]
  xd = feat(np.asarray(demo.observations), np.asarray(demo.actions))   # [N, F]
  r = ts.reward                                              # [T, E]
  T, E, F = x.shape
  flat = x.reshape(T * E, F)
  mu_r, sd_r = flat.mean(0), flat.std(0) + 1e-6
  mu_d = xd.mean(0)
  d = (mu_d - mu_r) / sd_r
  feat_corr = [pooled_corr(flat[:, j], r) if flat[:, j].std() > 1e-9 else 0.0
               for j in range(F)]
  zr, zd = (flat - mu_r) / sd_r, (xd - mu_r) / sd_r
  cov = np.cov(zr.T) + np.cov(zd.T) + 1e-3 * np.eye(F)
  w = np.linalg.solve(cov, zd.mean(0) - zr.mean(0))
  fisher = (zr @ w).reshape(T, E)
  g_out = train_swil(env, a.variant, ts, demo, a.updates, a.seed)
  vel = rollout.FORWARD_VELOCITY_OBS_INDEX[env]
  order = np.argsort(-np.abs(d))
  return {
      "env": env, "feature_size": F, "obs_size": ts.observation.shape[-1],
      "random_transitions": int(T * E), "demo_transitions": int(xd.shape[0]),
      "random_reward_mean": float(r.mean()), "random_reward_std": float(r.std()),
      "forward_velocity_feature": int(vel),
      "forward_velocity": {"d": float(d[vel]), "corr_env_reward": feat_corr[vel],
                           "rank_by_abs_d": int(np.where(order == vel)[0][0]) + 1},
      "top_features_by_abs_d": [{"feature": int(j), "d": float(d[j]),
                                 "corr_env_reward": feat_corr[j]} for j in order[:6]],
      "abs_d_median": float(np.median(np.abs(d))),
      "fisher": {"corr_pooled": pooled_corr(fisher, r),
                 "corr_across_envs": across_env_corr(fisher, r),
                 "weight_share_forward_velocity": float(w[vel] ** 2 / (w ** 2).sum())},
      "g": {str(u): {"corr_pooled": pooled_corr(o["g"].reshape(T, E), r),
                     "corr_across_envs": across_env_corr(o["g"].reshape(T, E), r)}
            for u, o in g_out.items()},
      "swil_reward": {str(u): {"corr_pooled": pooled_corr(o["reward"].reshape(T, E), r),
                               "corr_across_envs": across_env_corr(o["reward"].reshape(T, E), r),
                               "mean": float(o["reward"].mean()),
                               "std": float(o["reward"].std()),
                               "corr_with_g": pooled_corr(o["reward"], o["g"])}
                      for u, o in g_out.items()},
      **{f"swil_reward_{k}": {str(u): {
          "corr_pooled": pooled_corr(o[f"reward_{k}"].reshape(T, E), r),
          "corr_across_envs": across_env_corr(o[f"reward_{k}"].reshape(T, E), r),
          "corr_with_g": pooled_corr(o[f"reward_{k}"], o["g"])} for u, o in g_out.items()}
         for k in READ_AS},
  }


def main() -> None:
  p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
  p.add_argument("--envs", default=",".join(ENVS))
  p.add_argument("--num-envs", type=int, default=16)
  p.add_argument("--steps", type=int, default=1000, help="random-action steps per env")
  p.add_argument("--updates", default="10,50,200,1000",
                 help="projection-net update counts at which g is read")
  p.add_argument("--seed", type=int, default=0)
  p.add_argument("--variant", default="authors-unit-weight", choices=tuple(common.VARIANTS),
                 help="the SWIL configuration whose reward is read (experiments/common.py "
                      "VARIANTS; the default: the authors' pipeline with unit atom weights, "
                      "no spectral norm)")
  p.add_argument("--results", default=str(RESULTS))
  a = p.parse_args()
  a.updates = [int(u) for u in a.updates.split(",")]
  t0 = time.time()
  recs = []
  for env in a.envs.split(","):
    rec = env_record(env, a)
    recs.append(rec)
    g = ", ".join(f"{u}: {v['corr_across_envs']:.2f}" for u, v in rec["g"].items())
    sr = "; ".join(
        f"{name} " + ", ".join(f"{u}: {v['corr_across_envs']:.2f} (g {v['corr_with_g']:.2f})"
                               for u, v in rec[key].items())
        for name, key in [("check", "swil_reward")] + [(k, f"swil_reward_{k}") for k in READ_AS])
    fv = rec["forward_velocity"]
    print(f"{env}: fisher corr {rec['fisher']['corr_across_envs']:.2f} (pooled "
          f"{rec['fisher']['corr_pooled']:.2f}); g corr by updates {g}; SWIL reward corr by "
          f"updates {sr}; forward velocity d {fv['d']:.2f} (rank {fv['rank_by_abs_d']} of "
          f"{rec['feature_size']}), median |d| {rec['abs_d_median']:.2f}", flush=True)
  out = dict(common.provenance(), envs=recs, wall_seconds=time.time() - t0,
             config={"num_envs": a.num_envs, "steps": a.steps, "updates": a.updates,
                     "seed": a.seed, "space": "sa",
                     "variant": a.variant,
                     "swil": "common.check_config(env, variant): its disc and reward"},
             command="python experiments/early_separation.py"
             + ("" if a.envs == ",".join(ENVS) else f" --envs {a.envs}")
             + ("" if a.variant == "authors-unit-weight" else f" --variant {a.variant}"))
  path = Path(a.results) / "early_separation_cpu.json"
  path.write_text(json.dumps(out, indent=1))
  print(f"wrote {path} ({time.time() - t0:.0f} s)")


if __name__ == "__main__":
  main()

"""Benchmark: the atom-replacement reward against one `jnp.sort` of the atoms.

For B in {256, 4096}, K in {1, 10, 64}, n in {1e3, 1e4, 1e5} (expert m = n),
times the jitted `atom_replacement_reward(policy [K, n], expert [K, m],
samples [B, K])` and a jitted `jnp.sort` of unsorted [K, n] atoms on the same
device (warm-up call first, `block_until_ready`, median of repeats). At the
acceptance point (B=4096, K=10, n=1e4) it also times every `jnp.searchsorted`
method, an unequal expert size (m = n/2, which adds the quantile matching) and
`replace_atoms` (sequential and parallel).

Acceptance target: at B=4096, K=10, n=1e4 the reward costs at most 2x one sort.

Usage:
  python experiments/bench_reward.py --out experiments/results [--device-tag cpu]

Writes <out>/bench_reward_<device-tag or platform>.json.
"""
import argparse
import functools
import json
import os
import platform
import statistics
import sys
import time

import jax
import jax.numpy as jnp
import jaxlib
import numpy as np

from swil_jax.rewards import sliced_wasserstein as R

BATCHES = (256, 4096)
SLICES = (1, 10, 64)
ATOMS = (1_000, 10_000, 100_000)
ACCEPT = {"batch": 4096, "slices": 10, "atoms": 10_000}
TARGET_RATIO = 2.0


def time_call(fn, *args, budget_s: float, max_repeats: int,
              min_repeats: int = 3) -> dict:
  """Median wall time of fn(*args) after a warm-up (compile) call."""
  start = time.perf_counter()
  jax.block_until_ready(fn(*args))
  compile_s = time.perf_counter() - start
  times = []
  while len(times) < max_repeats:
    start = time.perf_counter()
    jax.block_until_ready(fn(*args))
    times.append(time.perf_counter() - start)
    if len(times) >= min_repeats and sum(times) > budget_s:
      break
  return {"median_s": statistics.median(times), "min_s": min(times),
          "repeats": len(times), "first_call_s": compile_s}


def make_data(key: jax.Array, slices: int, atoms: int, expert_atoms: int,
              batch: int) -> dict:
  key_pol, key_exp, key_smp = jax.random.split(key, 3)
  unsorted = jax.random.normal(key_pol, (slices, atoms))
  expert = jnp.sort(0.5 + 1.5 * jax.random.normal(key_exp,
                                                  (slices, expert_atoms)), -1)
  samples = 2.0 * jax.random.normal(key_smp, (batch, slices))
  return jax.block_until_ready({"unsorted": unsorted,
                                "policy": jnp.sort(unsorted, -1),
                                "expert": expert, "samples": samples})


def main() -> None:
  parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  parser.add_argument("--out", default="experiments/results")
  parser.add_argument("--device-tag", default=None,
                      help="file name tag (default: the platform, e.g. cpu)")
  parser.add_argument("--budget", type=float, default=None,
                      help="seconds of repeats per measurement (default 0.3 on "
                      "CPU, 1.0 elsewhere)")
  parser.add_argument("--max-repeats", type=int, default=50)
  args = parser.parse_args()

  device = jax.devices()[0]
  on_cpu = device.platform == "cpu"
  budget = args.budget if args.budget is not None else (0.3 if on_cpu else 1.0)
  default_method = R.default_search_method()
  sort_fn = jax.jit(lambda x: jnp.sort(x, axis=-1))

  def reward_fn(method):
    return jax.jit(functools.partial(R.atom_replacement_reward, method=method))

  t_start = time.perf_counter()
  key = jax.random.key(0)
  records = []
  extras = []
  for slices in SLICES:
    for atoms in ATOMS:
      data = make_data(key, slices, atoms, atoms, max(BATCHES))
      sort_t = time_call(sort_fn, data["unsorted"], budget_s=budget,
                         max_repeats=args.max_repeats)
      for batch in BATCHES:
        samples = data["samples"][:batch]
        rew_t = time_call(reward_fn(default_method), data["policy"],
                          data["expert"], samples, budget_s=budget,
                          max_repeats=args.max_repeats)
        rec = {"batch": batch, "slices": slices, "atoms": atoms,
               "expert_atoms": atoms, "method": default_method,
               "reward": rew_t, "sort": sort_t,
               "ratio_reward_over_sort": rew_t["median_s"] / sort_t["median_s"]}
        records.append(rec)
        print(f"B={batch:5d} K={slices:3d} n={atoms:6d}  reward "
              f"{rew_t['median_s'] * 1e3:9.3f} ms  sort "
              f"{sort_t['median_s'] * 1e3:9.3f} ms  ratio "
              f"{rec['ratio_reward_over_sort']:.3f}", flush=True)

      if (slices, atoms) != (ACCEPT["slices"], ACCEPT["atoms"]):
        continue
      batch = ACCEPT["batch"]
      samples = data["samples"][:batch]
      for method in ("scan", "scan_unrolled", "sort"):
        t = time_call(reward_fn(method), data["policy"], data["expert"],
                      samples, budget_s=budget, max_repeats=args.max_repeats)
        extras.append({"what": "reward", "method": method, "batch": batch,
                       "slices": slices, "atoms": atoms, "expert_atoms": atoms,
                       "time": t,
                       "ratio_over_sort": t["median_s"] / sort_t["median_s"]})
      half = data["expert"][:, ::2]
      t = time_call(reward_fn(default_method), data["policy"], half, samples,
                    budget_s=budget, max_repeats=args.max_repeats)
      extras.append({"what": "reward_unequal", "method": default_method,
                     "batch": batch, "slices": slices, "atoms": atoms,
                     "expert_atoms": half.shape[1], "time": t,
                     "ratio_over_sort": t["median_s"] / sort_t["median_s"]})
      for sequential in (True, False):
        for rb in BATCHES:
          fn = jax.jit(functools.partial(R.replace_atoms, sequential=sequential,
                                         method=default_method))
          t = time_call(fn, data["policy"], data["expert"],
                        data["samples"][:rb], budget_s=budget,
                        max_repeats=args.max_repeats)
          extras.append({"what": "replace_atoms", "sequential": sequential,
                         "method": default_method, "batch": rb,
                         "slices": slices, "atoms": atoms,
                         "expert_atoms": atoms, "time": t,
                         "ratio_over_sort": t["median_s"] / sort_t["median_s"]})
      for e in extras:
        print(f"  {e['what']:15s} {e.get('method', ''):13s} "
              f"seq={e.get('sequential', '-')!s:5s} B={e['batch']:5d} "
              f"m={e['expert_atoms']:6d} {e['time']['median_s'] * 1e3:9.3f} ms"
              f"  ratio {e['ratio_over_sort']:.3f}", flush=True)

  accept = next(r for r in records if r["batch"] == ACCEPT["batch"]
                and r["slices"] == ACCEPT["slices"]
                and r["atoms"] == ACCEPT["atoms"])
  result = {
      "benchmark": "atom_replacement_reward vs jnp.sort of the [K, n] atoms",
      "device_kind": device.device_kind,
      "platform": device.platform,
      "device_count": jax.device_count(),
      "host_cpu_count": os.cpu_count(),
      "versions": {"jax": jax.__version__, "jaxlib": jaxlib.__version__,
                   "numpy": np.__version__,
                   "python": platform.python_version()},
      "dtype": "float32",
      "grid": {"batch": list(BATCHES), "slices": list(SLICES),
               "atoms": list(ATOMS), "expert_atoms": "= atoms"},
      "timing": {"warmup_calls": 1, "statistic": "median",
                 "budget_s_per_measurement": budget,
                 "max_repeats": args.max_repeats, "min_repeats": 3},
      "default_search_method": default_method,
      "records": records,
      "acceptance_point_extras": extras,
      "acceptance": {**ACCEPT, "target_ratio": TARGET_RATIO,
                     "ratio": accept["ratio_reward_over_sort"],
                     "passed": accept["ratio_reward_over_sort"] <= TARGET_RATIO},
      "total_wall_s": time.perf_counter() - t_start,
  }
  os.makedirs(args.out, exist_ok=True)
  tag = args.device_tag or device.platform
  path = os.path.join(args.out, f"bench_reward_{tag}.json")
  with open(path, "w") as f:
    json.dump(result, f, indent=2)
  print(f"acceptance ratio {accept['ratio_reward_over_sort']:.4f} "
        f"(target <= {TARGET_RATIO}); total {result['total_wall_s']:.1f} s; "
        f"wrote {path}", file=sys.stderr)


if __name__ == "__main__":
  main()

"""The point_goal learning check (tests/test_learning_check.py) as a benchmark with JSON.

  python experiments/probe_check.py
  python experiments/probe_check.py --one-program   # SWIL's own check as the test runs it

Arms, same 2 seeds, `swil_jax.probe.check_config` (2256 env steps): "sac" (ground-truth
reward: the positive control), "swil" (the max-sw preset, `--preset max-sw`: max-SW loss,
10 unbounded slices, nearest rule, relabelled per batch, standardized), "zero" (SWIL reward
x 0) and "flipped" (x -1); and SWIL's own check, `probe.swil_check_config` (9000 env steps, the
potential reward on X = S): "potential", "potential-zero", "potential-flipped". Writes experiments/results/probe_check_point_goal_<platform>.json with
the final normalized return per seed (eval / demo return) and whether each arm reaches
the check's 0.45. `--one-program`: only SWIL's own check and its two controls, as ONE
vmapped program (`train(reward_factors=(1, 0, -1))`; tests/test_learning_check.py runs it with
SAC on the env reward as a fourth arm),
into probe_check_point_goal_<platform>_one_program.json.
"""
import argparse
import dataclasses
import json
import tempfile
import time
from pathlib import Path

from swil_jax import config, fileio, presets, probe, train

if __package__:   # python -m experiments.<script>, or imported as experiments.<script>
  from . import common
else:             # python experiments/<script>.py: Python imports from its folder first
  import common


CHECK = 0.45          # tests/test_learning_check.py: CHECK
SWIL_CHECK = 0.70     # tests/test_learning_check.py: SWIL_CHECK
# arm: (config builder, algo, reward factor). The first four: `probe.check_config` (2256
# steps) with the max-sw preset's SWIL settings (presets.PRESETS["max-sw"], as in
# tests/test_learning_check.py and the committed JSON); the last three: SWIL's own check,
# `probe.swil_check_config`.
# The factors are config.ARMS's: SWIL 1 and its controls zero 0, flipped -1; "sac" runs the
# algorithm as configured.
ARMS = {"sac": ("check", "sac", config.ARMS["swil"][0]),
        **{arm: ("check", "swil", config.ARMS[arm][0]) for arm in ("swil", *config.CONTROLS)},
        **{"potential" + ("" if arm == "swil" else f"-{arm}"):
           ("swil_check", "swil", config.ARMS[arm][0]) for arm in ("swil", *config.CONTROLS)}}
THRESHOLD = {"check": CHECK, "swil_check": SWIL_CHECK}
def _check_config_max_sw(demos: str, **kw):
  return config.config_from_dict(presets.PRESETS["max-sw"], base=probe.check_config(demos, **kw))


BUILD = {"check": _check_config_max_sw, "swil_check": probe.swil_check_config}


def one_program(demos: str, out: dict) -> None:
  """The potential arms as one train(reward_factors=...) call; fills out["arms"]."""
  arms = [a for a, (which, _, _) in ARMS.items() if which == "swil_check"]
  cfg = probe.swil_check_config(demos)
  t0 = time.time()
  r = train.train(cfg, seeds=2, reward_factors=tuple(ARMS[a][2] for a in arms))
  for i, arm in enumerate(arms):
    norm = r.normalized_return[2 * i: 2 * i + 2].tolist()
    out["arms"][arm] = {"config": "swil_check", "env_steps": cfg.total_steps,
                        "reward_factor": ARMS[arm][2], "normalized_per_seed": norm,
                        "normalized_mean": sum(norm) / 2, "passes": sum(norm) / 2 >= SWIL_CHECK,
                        "threshold": SWIL_CHECK}
    print(arm, norm, flush=True)
  out["wall_seconds"] = time.time() - t0


def main() -> None:
  p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
  p.add_argument("--one-program", action="store_true",
                 help="only SWIL's own check and its two controls, as one vmapped program")
  a = p.parse_args()
  demos = probe.save_goal_demos(Path(tempfile.mkdtemp()) / "point_goal")
  out = {"env": probe.NAME, "check": CHECK, "swil_check": SWIL_CHECK, "seeds": 2, "arms": {},
         **common.provenance()}
  if a.one_program:
    one_program(demos, out)
    out["swil_check_config"] = dataclasses.asdict(probe.swil_check_config(demos))
    path = (Path(__file__).resolve().parent / "results"
            / f"probe_check_{probe.NAME}_{out['platform']}_one_program.json")
    fileio.atomic_write(path, json.dumps(out, indent=2))
    print(path)
    return
  for arm, (which, algo, m) in ARMS.items():
    cfg = config.with_reward_factor(BUILD[which](demos, algo=algo), m)
    t0 = time.time()
    r = train.train(cfg, seeds=2)
    norm = r.normalized_return.tolist()
    out["arms"][arm] = {"config": which, "env_steps": cfg.total_steps,
                        "normalized_per_seed": norm, "normalized_mean": sum(norm) / 2,
                        "passes": sum(norm) / 2 >= THRESHOLD[which],
                        "threshold": THRESHOLD[which], "wall_seconds": time.time() - t0}
    print(arm, norm, flush=True)
  out["config"] = dataclasses.asdict(_check_config_max_sw(demos))
  out["swil_check_config"] = dataclasses.asdict(probe.swil_check_config(demos))
  path = Path(__file__).resolve().parent / "results" / f"probe_check_{probe.NAME}_{out['platform']}.json"
  fileio.atomic_write(path, json.dumps(out, indent=2))
  print(path)


if __name__ == "__main__":
  main()

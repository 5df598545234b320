"""Resume == the uninterrupted run, bit for bit, at XLA's default optimization level.

The suite compiles at `--xla_backend_optimization_level=0` (tests/conftest.py), so its other
bitwise checks test programs that a user's run does not execute. Here a fresh Python with
the caller's XLA_FLAGS removed (XLA's defaults, as `python -m swil_jax.train` runs) trains a
tiny SWIL run on point_goal (16x16 nets) three times: uninterrupted; cut after its first chunk
(`stop_after_chunks`); resumed from that chunk's checkpoint. Metrics (wall time aside),
eval returns and every leaf of the final train state must be equal.
"""
import json
import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent

SCRIPT = r"""
import dataclasses, json, os, sys
import jax, numpy as np
sys.path.insert(0, sys.argv[2])   # tests/: conftest's GOAL_ENV, test_train's tiny config
from test_train import strip_time, tiny
from conftest import GOAL_ENV
from swil_jax import train
from swil_jax.checkpoint import is_key

out = sys.argv[1]
cfg = tiny(sys.argv[3], env=GOAL_ENV, total_steps=456, log_every=100, eval_every=100,
           checkpoint_every=100)
# 16x16 actor, critics and projection net: the bitwise resume does not depend on the widths,
# and at 256x256 running the updates takes a large part of a tiny run's time.
cfg = dataclasses.replace(
    cfg, sac=dataclasses.replace(cfg.sac, policy_hidden=(16, 16), q_hidden=(16, 16)),
    disc=dataclasses.replace(cfg.disc, hidden=(16, 16)))
full = train.train(cfg, out_dir=out + "/full")
train.train(cfg, out_dir=out + "/part", stop_after_chunks=1)
resumed = train.train(cfg, out_dir=out + "/part", resume=True)
events = [json.loads(s) for s in open(out + "/part/events.jsonl")]
leaves = lambda s: [np.asarray(jax.random.key_data(x) if is_key(x) else x)
                    for x in jax.tree.leaves(jax.device_get(s))]
a, b = leaves(full.state), leaves(resumed.state)
print(json.dumps({
    "xla_flags": os.environ.get("XLA_FLAGS", ""),
    "resumed_from": [e["resumed_from_chunk"] for e in events if e.get("resumed")],
    "chunks": len(full.metrics),
    "metrics_equal": strip_time(full.metrics) == strip_time(resumed.metrics),
    "returns_equal": bool(np.array_equal(full.eval_returns, resumed.eval_returns)),
    "leaves": len(a),
    "unequal_leaves": [i for i, (x, y) in enumerate(zip(a, b))
                       if x.dtype != y.dtype or x.shape != y.shape or not np.array_equal(x, y)],
}))
"""


def test_resume_is_bitwise_the_uninterrupted_run_at_xla_default_optimization(goal_demos,
                                                                             tmp_path):
  env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
  # The script imports conftest (GOAL_ENV), which adds the fast-compile flags unless this is 1.
  env.update(JAX_PLATFORMS="cpu", SWIL_TEST_XLA_OPT="1")
  p = subprocess.run([sys.executable, "-c", SCRIPT, str(tmp_path), str(ROOT / "tests"),
                      goal_demos], capture_output=True, text=True, timeout=600, env=env,
                     cwd=ROOT)
  assert p.returncode == 0, p.stderr[-3000:]
  got = json.loads(p.stdout.strip().splitlines()[-1])
  assert "optimization_level" not in got["xla_flags"], got["xla_flags"]   # as the script ran
  assert got["resumed_from"] == [1] and got["chunks"] == 2, got   # restored, not started over
  assert got["metrics_equal"] and got["returns_equal"], got
  assert got["leaves"] > 10 and got["unequal_leaves"] == [], got

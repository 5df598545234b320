"""The CLI on an env preset with the MJX backend checkpoints and resumes exactly.

MJX pipeline states hold zero-size leaves (hopper: `act`, `mocap_pos`, `sensordata`, ...
of shape [runs, envs, 0, ...]), which orbax refuses to save; swil_jax/checkpoint.py keeps
them out of the arrays and rebuilds them from the template. The runs here take the path of
`python -m swil_jax.train --env hopper` (the hopper env preset: MJX, the default SWIL
pipeline, checkpoints) at a tiny size, each in its own `python -m swil_jax.train` process,
as a user runs them. The resume finds the first run's programs in the suite's persistent
compilation cache (tests/conftest.py). In one process they would not: tracing MJX
hopper's programs a second time in a process lowers one jnp helper (`_where`) into one more
private function, so the module's hash, the cache key, differs (measured: init, chunk and
evaluate all missed, about 60 s of compiling per run). A resume to a larger --total_steps
is tested on point_goal (test_reliability.py::test_resume_with_a_larger_total_steps_...).
"""
import json
import shutil
from pathlib import Path

from swil_jax.runlog import TIMING_KEYS
from test_reliability import _assert_bitwise, _restore_raw
from test_reliability import cli  # noqa: F401  (the fixture: the CLI as a subprocess)

# The hopper preset at a tiny size: 2 envs, 8x8 nets; a 16-step prefill, then chunks of 16
# env steps (the projection net every 8), each evaluated and checkpointed.
TINY_HOPPER = ["--env", "hopper", "--num_envs", "2", "--env.episode_length", "20",
               "--learning_starts", "16", "--log_every", "16", "--eval_every", "16",
               "--checkpoint_every", "16", "--eval_episodes", "1", "--buffer_size", "128",
               "--sac.batch_size", "16", "--sac.policy_hidden", "8,8", "--sac.q_hidden", "8,8",
               "--disc.hidden", "8,8", "--disc.batch_size", "16", "--disc.update_every", "8",
               "--reward.num_atoms", "16", "--no-progress"]
WALL_TIME = TIMING_KEYS


def _metrics(run: Path) -> list[dict]:
  lines = [json.loads(s) for s in (run / "metrics.jsonl").read_text().splitlines()]
  return [{k: v for k, v in m.items() if k not in WALL_TIME} for m in lines]


def test_mjx_preset_run_checkpoints_and_a_killed_copy_resumes_to_the_same_run(cli, tmp_path):
  full, part = tmp_path / "full", tmp_path / "part"
  rc, _, err = cli.run(*TINY_HOPPER, "--total_steps", "48", "--out", full,   # 2 chunks
                       timeout=900)   # compiles MJX hopper's programs
  assert rc == 0, err[-3000:]
  assert sorted(p.name for p in (full / "checkpoints").iterdir()) == ["1", "2"]
  # The checkpoints hold the MJX state's zero-size leaves by shape and dtype.
  meta = json.loads((full / "checkpoints" / "1" / "meta" / "metadata").read_text())
  empty = meta["_integrity"]["empty"]
  assert len(empty) >= 3 and all(0 in shape for _, shape in empty.values()), empty
  # What a kill right after chunk 1's checkpoint leaves: the run directory without what
  # chunk 2 and the end of the run wrote (checkpoint 2, the policy, the summary); the
  # metrics line of chunk 2 stays, as a kill mid-save would leave it (the resume drops it).
  # Killing a real process is tested on point_goal (tests/test_reliability.py); here the
  # point is restoring an MJX state, zero-size leaves included, and continuing bitwise.
  shutil.copytree(full, part)
  shutil.rmtree(part / "checkpoints" / "2")
  shutil.rmtree(part / "policy")
  (part / "summary.json").unlink()
  rc, out, err = cli.run("--resume", "--out", part, timeout=900)
  assert rc == 0, err[-3000:]
  assert _metrics(part) == _metrics(full)
  assert [m["chunk"] for m in _metrics(part)] == [1, 2]
  summary = json.loads(out.strip().splitlines()[-1])
  assert summary["eval_return_mean_per_seed"] == _metrics(full)[-1]["eval_return_per_seed"]
  events = [json.loads(s) for s in (part / "events.jsonl").read_text().splitlines()]
  assert [e["resumed_from_chunk"] for e in events if "resumed_from_chunk" in e] == [1]
  # The whole final train state (replay, MJX env state, SAC, atoms, key) and the policy.
  _assert_bitwise(_restore_raw(part / "checkpoints" / "2" / "state"),
                  _restore_raw(full / "checkpoints" / "2" / "state"))
  _assert_bitwise(_restore_raw(part / "policy"), _restore_raw(full / "policy"))
  # A smaller budget than the stored one is refused before anything is built, naming the
  # field; nothing changes.
  before = (part / "config.json").read_text()
  rc, _, err = cli.run("--resume", "--out", part, "--total_steps", "32")
  assert rc == 2
  assert "total_steps: stored 48, given 32" in err
  assert (part / "config.json").read_text() == before

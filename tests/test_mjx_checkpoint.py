"""The CLI on an env preset with the MJX backend checkpoints, resumes and extends exactly.

MJX pipeline states hold zero-size leaves (hopper: `act`, `mocap_pos`, `sensordata`, ...
of shape [runs, envs, 0, ...]), which orbax refuses to save; swil_jax/checkpoint.py keeps
them out of the arrays and rebuilds them from the template. The runs here take the path of
`python -m swil_jax.train --env hopper` (the hopper env preset: MJX, the default SWIL
pipeline, checkpoints) at a tiny size, each in its own `python -m swil_jax.train` process,
as a user runs them. The second and third runs find the first's programs in the suite's
persistent compilation cache (tests/conftest.py). In one process they would not: tracing MJX
hopper's programs a second time in a process lowers one jnp helper (`_where`) into one more
private function, so the module's hash, the cache key, differs (measured: init, chunk and
evaluate all missed, about 60 s of compiling per run).
"""
import json
from pathlib import Path

from test_reliability import cli  # noqa: F401  (the fixture: the CLI as a subprocess)

# The hopper preset at a tiny size: 2 envs, 8x8 nets; a 16-step prefill, then chunks of 16
# env steps (the projection net every 8), each evaluated and checkpointed.
TINY_HOPPER = ["--env", "hopper", "--num_envs", "2", "--env.episode_length", "20",
               "--learning_starts", "16", "--log_every", "16", "--eval_every", "16",
               "--checkpoint_every", "16", "--eval_episodes", "1", "--buffer_size", "128",
               "--sac.batch_size", "16", "--sac.policy_hidden", "8,8", "--sac.q_hidden", "8,8",
               "--disc.hidden", "8,8", "--disc.batch_size", "16", "--disc.update_every", "8",
               "--reward.num_atoms", "16", "--no-progress"]
WALL_TIME = ("steps_per_sec", "chunk_seconds")


def _metrics(run: Path) -> list[dict]:
  lines = [json.loads(s) for s in (run / "metrics.jsonl").read_text().splitlines()]
  return [{k: v for k, v in m.items() if k not in WALL_TIME} for m in lines]


def test_mjx_preset_run_checkpoints_and_resume_with_a_larger_budget_matches(cli, tmp_path):
  full, part = tmp_path / "full", tmp_path / "part"

  def main(*argv: str) -> tuple[int, str, str]:
    return cli.run(*argv, timeout=900)   # the first run compiles MJX hopper's programs

  rc, _, err = main(*TINY_HOPPER, "--total_steps", "48", "--out", full)   # 2 chunks
  assert rc == 0, err[-3000:]
  rc, _, err = main(*TINY_HOPPER, "--total_steps", "32", "--out", part)   # 1 chunk
  assert rc == 0, err[-3000:]
  # The stopped run's checkpoint holds the MJX state's zero-size leaves by shape and dtype.
  meta = json.loads((part / "checkpoints" / "1" / "meta" / "metadata").read_text())
  empty = meta["_integrity"]["empty"]
  assert len(empty) >= 3 and all(0 in shape for _, shape in empty.values()), empty
  assert _metrics(part) == _metrics(full)[:1]
  # Continued to the larger budget: the run that had it from the start, bitwise.
  rc, out, err = main("--resume", "--out", part, "--total_steps", "48")
  assert rc == 0, err[-3000:]
  assert _metrics(part) == _metrics(full)
  assert [m["chunk"] for m in _metrics(part)] == [1, 2]
  summary = json.loads(out.strip().splitlines()[-1])
  assert summary["eval_return_mean_per_seed"] == _metrics(full)[-1]["eval_return_per_seed"]
  stored = json.loads((part / "config.json").read_text())
  assert stored["config"]["total_steps"] == 48
  assert stored["config"] == json.loads((full / "config.json").read_text())["config"]
  events = [json.loads(s) for s in (part / "events.jsonl").read_text().splitlines()]
  assert {"total_steps": 48, "stored_total_steps": 32} in [
      {k: e[k] for k in ("total_steps", "stored_total_steps") if k in e} for e in events]
  # A smaller budget than the stored one is refused, naming the field; nothing changes.
  before = (part / "config.json").read_text()
  rc, _, err = main("--resume", "--out", part, "--total_steps", "32")
  assert rc == 2
  assert "total_steps: stored 48, given 32" in err
  assert (part / "config.json").read_text() == before

"""Where the wall time of the CLI's runs goes: `python -m swil_jax.train` end to end.

  python experiments/bench_wall_clock.py --env humanoid --seeds 1,5 --repeat   # a GPU
  python experiments/bench_wall_clock.py --preset probe --repeat               # this CPU
  python experiments/bench_wall_clock.py --env hopper --preset cpu --steps 20000 --repeat
  python experiments/bench_wall_clock.py --env humanoid --sigterm-at 240   # stop + --resume

Each run is the CLI in a subprocess (`--no-progress`, its own run directory), at the env's
or preset's defaults unless --steps sets total_steps (the humanoid default: 1M env steps,
eval every 50k, a checkpoint every 100k). It records the process's wall time, the run's
own `wall_seconds`, `time_breakdown` and `seconds_to_first_chunk` (summary.json,
swil_jax/runlog.py: TimeBreakdown), and the share of the post-compile wall in chunks:
chunks / (wall_seconds less the setup, compile and init parts), `post_compile_share`. All
runs of one invocation share a persistent compilation cache that starts empty
(--compile-cache, default a fresh temporary directory; the CLI's trace cache lives inside
it), so a run's first copy traces and compiles; with --repeat a second identical run
follows, and `first_chunk_speedup` is the first copy's seconds_to_first_chunk over the
second's (`trace_cache`, from summary.json: which programs each copy read or traced). A run killed by --time-limit is recorded with `timed_out` and what its run
directory holds: its env steps, and the breakdown of its last metrics line (`partial`: the
wall to that line, not to the kill). --sigterm-at S adds a run stopped by SIGTERM S seconds after its start
(it finishes the chunk in flight, checkpoints it, exits 0) and its `--resume` to the end.

Writes <out>/bench_wall_clock_<gpu|cpu>.json as {"runs": [...], provenance}, after every
run (a run of another invocation with other settings is kept; the same settings are
replaced), so a session cut short keeps what it measured. The parent process does not
start JAX (on a GPU it would hold the device's memory): the device and versions are the
ones the run directories record.
"""
import argparse
import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Optional

from swil_jax import fileio
from swil_jax.runlog import breakdown_of

if __package__:   # python -m experiments.bench_wall_clock, or imported as a module
  from .common import git_commit
else:             # python experiments/bench_wall_clock.py: Python imports from its folder
  from common import git_commit

ROOT = Path(__file__).resolve().parent.parent


# The parts of a run's wall that are not its training: building, compiling and the first
# state (swil_jax/runlog.py: TIME_PARTS). The evaluation program compiles while the first
# chunk runs, after the first chunk's dispatch, so the time to the first chunk alone does
# not hold every compile.
SETUP_PARTS = ("setup", "compile_init", "init", "restore", "compile_chunk", "compile_evaluate")


def post_compile_share(summary: dict) -> Optional[float]:
  """The chunks' seconds over the wall less every SETUP_PARTS second (None if unknown): the
  share of the training wall that the device spends in chunks (what evaluations,
  checkpoints and logging take is the rest)."""
  parts, wall = summary.get("time_breakdown"), summary.get("wall_seconds")
  if not parts or wall is None:
    return None
  rest = wall - sum(parts.get(k, 0.0) for k in SETUP_PARTS)
  return parts["chunks"] / rest if rest > 0 else None


def run_once(args: list[str], *, work: Path, cache: str, time_limit: float,
             sigterm_at: Optional[float] = None, resume: bool = False) -> dict:
  """One CLI run: its command, process seconds, exit code, and what summary.json and
  config.json say about it (or that it was killed at `time_limit`). `sigterm_at`: send
  SIGTERM that many seconds after the start (the run checkpoints its boundary and exits);
  `resume`: `--resume` the run directory instead of starting it."""
  out = work / "run"
  if not resume:
    shutil.rmtree(out, ignore_errors=True)
  flags = ["--resume"] if resume else [*args]
  cmd = [sys.executable, "-m", "swil_jax.train", *flags, "--no-progress", "--out", str(out),
         "--compile-cache", cache]
  print("[run]", " ".join(cmd), flush=True)
  t0 = time.perf_counter()
  p = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
  try:
    if sigterm_at is not None:
      try:
        p.wait(timeout=sigterm_at)
      except subprocess.TimeoutExpired:
        p.send_signal(signal.SIGTERM)
    _, err = p.communicate(timeout=max(1.0, time_limit - (time.perf_counter() - t0)))
    code, timed_out = p.returncode, False
  except subprocess.TimeoutExpired:
    p.kill()
    _, err = p.communicate()
    code, timed_out = None, True
  args = ["--resume", "--out", "RUN"] if resume else args
  record = {"command": " ".join(["python -m swil_jax.train", *args]),
            "process_seconds": time.perf_counter() - t0, "returncode": code,
            "timed_out": timed_out}
  cfg_path, summary_path = out / "config.json", out / "summary.json"
  if cfg_path.exists():
    stored = json.loads(cfg_path.read_text())
    record.update(env=stored["config"]["env"]["name"], seeds=stored["seeds"],
                  total_steps=stored["config"]["total_steps"],
                  eval_every=stored["config"]["eval_every"],
                  checkpoint_every=stored["config"]["checkpoint_every"],
                  num_envs=stored["config"]["num_envs"], device=stored.get("device"),
                  versions=stored.get("versions"))
  if summary_path.exists():
    s = json.loads(summary_path.read_text())
    record.update({k: s.get(k) for k in ("env_steps", "wall_seconds", "time_breakdown",
                                         "seconds_to_first_chunk", "train_seconds",
                                         "eval_return_mean_per_seed", "trace_cache")})
    if "compile_ahead" in s:   # --compile-ahead: each background compile's seconds
      record["compile_ahead"] = s["compile_ahead"]
    record["chunk_share_post_compile"] = post_compile_share(s)
  elif (out / "metrics.jsonl").exists():   # killed or failed: how far it got, and the
    lines = (out / "metrics.jsonl").read_text().splitlines()   # breakdown to its last line
    last = json.loads(lines[-1]) if lines else {}
    record["env_steps"] = last.get("env_steps", 0)
    parts = breakdown_of(last)
    if parts:
      record.update(partial=True, wall_seconds=last["wall_seconds"], time_breakdown=parts,
                    seconds_to_first_chunk=last["seconds_to_first_chunk"])
      record["chunk_share_post_compile"] = post_compile_share(record)
  time_line = [x for x in err.splitlines() if x.startswith("time: ")]
  record["time_line"] = time_line[-1] if time_line else None
  if sigterm_at is not None:
    record["sigterm_at"] = sigterm_at
    record["stderr_last_line"] = (err.strip().splitlines() or [""])[-1]
  if code not in (0, None):
    record["stderr_tail"] = err[-2000:]
  print("[done]", json.dumps({k: record.get(k) for k in (
      "env", "seeds", "env_steps", "process_seconds", "wall_seconds",
      "seconds_to_first_chunk", "chunk_share_post_compile", "timed_out")}), flush=True)
  if record["time_line"]:
    print(record["time_line"], flush=True)
  return record


def keep_record(run: Path, keep: Optional[str], label: str) -> None:
  """Copies the run directory's record (RECORD_FILES and policy/) to keep/label, if keep."""
  if not keep:
    return
  dest = Path(keep) / label
  shutil.rmtree(dest, ignore_errors=True)
  dest.mkdir(parents=True)
  for name in RECORD_FILES:
    if (run / name).exists():
      shutil.copy2(run / name, dest / name)
  if (run / "policy").is_dir():
    shutil.copytree(run / "policy", dest / "policy")


# What --keep copies of a run directory besides policy/ (checkpoints stay behind: GBs).
RECORD_FILES = ("config.json", "metrics.jsonl", "events.jsonl", "summary.json")


def _key(r: dict) -> tuple:
  """The settings of a run: runs of other invocations with other settings are kept."""
  return (r.get("command"), r.get("copy"), r.get("device"))


def write(path: Path, runs: list[dict], extra: dict) -> None:
  """Merges `runs` into the file at `path` (same settings replaced) and writes it."""
  old = json.loads(path.read_text()).get("runs", []) if path.exists() else []
  mine = {_key(r) for r in runs}
  merged = [r for r in old if _key(r) not in mine] + runs
  path.parent.mkdir(parents=True, exist_ok=True)
  fileio.atomic_write(path, json.dumps({"runs": merged, **extra}, indent=2))


def main(argv: Optional[list[str]] = None) -> None:
  p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
  p.add_argument("--env", default=None, help="--env of the runs (default: the preset's)")
  p.add_argument("--preset", default=None, help="--preset of the runs")
  p.add_argument("--seeds", default="1", help="comma-separated --seeds values, one run each")
  p.add_argument("--steps", type=int, default=None,
                 help="--total_steps (default: the env's or preset's)")
  p.add_argument("--repeat", action="store_true",
                 help="a second identical run after each: the compile cache's effect")
  p.add_argument("--time-limit", type=float, default=3600.0,
                 help="seconds per run before it is killed (recorded as timed_out)")
  p.add_argument("--sigterm-at", type=float, default=None,
                 help="also: a run SIGTERMed this many seconds after its start, then resumed "
                      "(`--resume`) to its end (first --seeds value)")
  p.add_argument("--compile-cache", default=None,
                 help="the runs' compilation cache (default: a fresh temporary directory)")
  p.add_argument("--device", choices=("gpu", "cpu"), default=None,
                 help="the result file's name: bench_wall_clock_<device>.json (default: "
                      "gpu when nvidia-smi lists one)")
  p.add_argument("--out", default=str(ROOT / "experiments" / "results"),
                 help="directory of the result file")
  p.add_argument("--keep", default=None, metavar="DIR",
                 help="copy each run's record (config.json, metrics.jsonl, events.jsonl, "
                      "summary.json, policy/; not its checkpoints) to DIR/seeds<N>-<copy>")
  p.add_argument("extra", nargs="*", help="more CLI flags for every run (after --)")
  a = p.parse_args(argv)
  device = a.device or ("gpu" if shutil.which("nvidia-smi") and subprocess.run(
      ["nvidia-smi", "-L"], capture_output=True).returncode == 0 else "cpu")
  path = Path(a.out) / f"bench_wall_clock_{device}.json"
  work = Path(tempfile.mkdtemp(prefix="bench_wall_clock_"))
  cache = a.compile_cache or str(work / "jax_cache")
  base = ([f"--env={a.env}"] if a.env else []) + ([f"--preset={a.preset}"] if a.preset else [])
  base += [f"--total_steps={a.steps}"] if a.steps else []
  base += a.extra
  extra = {"commit": git_commit(), "host_cpus": os.cpu_count(),
           "bench_command": " ".join(sys.argv),
           "time": time.strftime("%Y-%m-%dT%H:%M:%S"),
           "compile_cache": "fresh per invocation" if a.compile_cache is None else cache}
  runs: list[dict] = []
  for seeds in [int(s) for s in a.seeds.split(",")]:
    copies = []
    for copy in (1, 2) if a.repeat else (1,):
      r = run_once([*base, f"--seeds={seeds}"], work=work, cache=cache,
                   time_limit=a.time_limit)
      r["copy"] = copy   # 1: compiles (unless the cache already held it); 2: the same again
      keep_record(work / "run", a.keep, f"seeds{seeds}-{copy}")
      copies.append(r)
      runs.append(r)
      if len(copies) == 2 and all(c.get("seconds_to_first_chunk") for c in copies):
        r["first_chunk_speedup"] = (copies[0]["seconds_to_first_chunk"]
                                    / copies[1]["seconds_to_first_chunk"])
        r["process_speedup"] = copies[0]["process_seconds"] / copies[1]["process_seconds"]
      write(path, runs, extra)
  if a.sigterm_at is not None:
    seeds = int(a.seeds.split(",")[0])
    for r in (run_once([*base, f"--seeds={seeds}"], work=work, cache=cache,
                       time_limit=a.time_limit, sigterm_at=a.sigterm_at),
              run_once([], work=work, cache=cache, time_limit=a.time_limit, resume=True)):
      r["copy"] = "sigterm" if "sigterm_at" in r else "resumed"
      if r["copy"] == "resumed":   # both ran in one directory: it holds the resumed run
        keep_record(work / "run", a.keep, f"seeds{seeds}-resumed")
      runs.append(r)
      write(path, runs, extra)
  shutil.rmtree(work, ignore_errors=True)
  print("wrote", path, flush=True)


if __name__ == "__main__":
  main()

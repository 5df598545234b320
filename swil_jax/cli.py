"""The command line: `python -m swil_jax.train` (or `python -m swil_jax.cli`).

`build_parser` makes one flag per config field (`--section.field VALUE`, documented by
`configdocs.flag_docs`, the fields' metadata) plus the run flags (--seeds, --out, --resume,
...); `config_from_args` resolves them with `presets.resolve` (defaults < the final env's
preset < --preset < --config < flags), the one
resolution train() and experiments/ share; `main` turns every config, demo and checkpoint error into one line `error: ...` (exit 2)
and calls `train.train` (exit codes: docs/cluster.md). docs/architecture.md, "The CLI".
"""
import argparse
import dataclasses
import json
import os
import sys
from pathlib import Path
from typing import Any, Optional, Sequence

from swil_jax import config as config_lib
from swil_jax import configdocs
from swil_jax import cpu_devices
from swil_jax import preempt
from swil_jax import presets
from swil_jax import sharding
from swil_jax import train as train_lib
from swil_jax.config import ConfigError, TrainConfig, config_from_dict


class _HelpFormatter(argparse.HelpFormatter):
  """Wraps help text between words only: "gail-ppo", "1/n" and "--env.name" stay whole."""

  def _split_lines(self, text: str, width: int) -> list[str]:
    import textwrap
    return textwrap.wrap(" ".join(text.split()), width, break_on_hyphens=False,
                         break_long_words=False)


class _Parser(argparse.ArgumentParser):
  """An argparse error is one line, like every other CLI error ("error: ...", exit 2),
  instead of a usage that names every flag."""

  def error(self, message: str):
    self.exit(2, f"error: {message} (see {self.prog} --help)\n")


def flag_metavar(doc: configdocs.FlagDoc) -> str:
  """The allowed values of a config flag, as `--help` shows them after its name."""
  if doc.choices is not None:
    return "{" + ",".join(map(str, doc.choices)) + "}"
  base, _, optional = doc.kind.partition("|")
  shown = {"bool": "{true,false}", "ints": "INT,INT,..."}.get(base, base.upper())
  return shown + ("|none" if optional else "")


def _add_flags(parser: argparse.ArgumentParser) -> None:
  """One flag per config field (`--section.field`), documented by configdocs.flag_docs (the
  fields' metadata); a flag is in the namespace only when given (presets stay underneath)."""
  groups: dict[str, Any] = {}
  default = TrainConfig()
  sections = {f.name: type(getattr(default, f.name)) for f in dataclasses.fields(default)}
  for doc in configdocs.flag_docs():
    section = doc.name.split(".")[0] if "." in doc.name else ""
    if section not in groups:
      cls = sections.get(section, TrainConfig)
      title = f"{section}.* ({cls.__name__})" if section else "run (TrainConfig)"
      groups[section] = parser.add_argument_group(
          title, (cls.__doc__ or "").strip().split("\n")[0])
    # argparse %-formats help strings ("seeds % devices").
    bounds = f"; {doc.bounds}" if doc.bounds else ""
    text = f"{doc.help} (default {doc.default}{bounds})".replace("%", "%%")
    groups[section].add_argument("--" + doc.name, dest=doc.name, default=argparse.SUPPRESS,
                                 metavar=flag_metavar(doc), help=text)


def unflatten(flat: dict[str, Any]) -> dict[str, Any]:
  out: dict[str, Any] = {}
  for k, v in flat.items():
    parts = k.split(".")
    d = out
    for p in parts[:-1]:
      d = d.setdefault(p, {})
    d[parts[-1]] = v
  return out


def build_parser() -> argparse.ArgumentParser:
  p = _Parser(
      prog="python -m swil_jax.train", usage="%(prog)s [-h] [--FLAG VALUE ...]",
      formatter_class=_HelpFormatter,
      description="Train SWIL (or a baseline) on a Brax env; every config field is a flag "
                  "(--section.field VALUE; tuples comma-separated; booleans true/false). "
                  "Precedence: defaults < the env preset of the final env "
                  "(swil_jax/presets.py: ENV_PRESETS) < --preset < --config < flags. The "
                  "defaults shown are the dataclasses' (swil_jax/config.py), which the env "
                  "preset and --preset change in part.")
  for doc in configdocs.flag_docs():   # short flags: --env, --backend
    if doc.alias:
      p.add_argument("--" + doc.alias, dest=doc.name, default=argparse.SUPPRESS,
                     metavar=flag_metavar(doc), help=f"same as --{doc.name} (default {doc.default})")
  p.add_argument("--preset", default=None, metavar="{" + ",".join(presets.PRESETS) + "}",
                 help="named config overrides (swil_jax/presets.py: PRESETS); an env is "
                      "chosen with --env, not here")
  p.add_argument("--seeds", type=int, default=1, metavar="N",
                 help="number of seeds vmapped in one program")
  p.add_argument("--controls", nargs="?", const=",".join(config_lib.CONTROLS), default=None,
                 metavar="ARMS",
                 help="also run control arms beside SWIL in the same program, with the same "
                      "seeds: without a value the reward zeroed and sign-flipped (zero,flipped);"
                      " or a comma-separated list of zero, flipped, sac (SAC on the env's own "
                      "reward). Every per-seed figure then has one row per arm and seed; the "
                      "summary and swil_jax.plot show each arm; --resume keeps them")
  p.add_argument("--cpu-devices", type=int, default=None, metavar="N", dest="cpu_devices",
                 help="on a CPU: the cores as N XLA host devices of one thread each, the "
                      "runs (seeds x arms) sharded over them (swil_jax/cpu_devices.py: ~2x "
                      "faster per chunk on 2 cores for the imitation check's small nets; the "
                      "same maths, other float rounding); N must divide the runs. Default: one "
                      "device on all cores. Recorded in config.json: --resume takes the stored "
                      "N and refuses another")
  p.add_argument("--out", default=None, metavar="DIR", help="run directory")
  p.add_argument("--resume", action="store_true",
                 help="continue from the latest checkpoint in --out (with its config.json; "
                 "--total_steps N: continue to a larger budget)")
  p.add_argument("--config", default=None, metavar="FILE",
                 help="JSON file with (nested) config overrides")
  p.add_argument("--wandb", action="store_true", help="also log to Weights & Biases (if installed)")
  p.add_argument("--no-progress", action="store_true", help="no progress bar")
  p.add_argument("--compile-cache", default=None, metavar="DIR", dest="compile_cache",
                 help="JAX's persistent compilation cache: a second run of the same "
                      "configuration loads its compiled programs from DIR instead of "
                      "compiling them again, and its traced programs from "
                      "DIR/swil_jax-traces instead of tracing them (one device). "
                      f"Default: ${COMPILE_CACHE_ENV} if set (empty: "
                      "off), else $JAX_COMPILATION_CACHE_DIR if set, else "
                      "$XDG_CACHE_HOME/swil_jax/jax (~/.cache/swil_jax/jax)")
  p.add_argument("--no-compile-cache", action="store_true", dest="no_compile_cache",
                 help="trace and compile every program, with no persistent compilation "
                      "or trace cache")
  p.add_argument("--compile-ahead", action="store_true", dest="compile_ahead",
                 help="compile the chunk and evaluation programs on a background thread "
                      "while init compiles and runs (one device; the same numbers). On a "
                      "2-core CPU it was slower (the compiles share the cores); "
                      "experiments/bench_wall_clock.py measures it on a device")
  p.add_argument("--distributed", action="store_true",
                 help="multi-process run: jax.distributed.initialize() (auto-detects SLURM/OMPI; "
                      "also done when JAX_COORDINATOR_ADDRESS, JAX_NUM_PROCESSES, JAX_PROCESS_ID "
                      "are set); see docs/multihost.md")
  _add_flags(p)
  return p


# Flags that are not config fields (config flags are only in the namespace when given).
_CLI_ONLY = ("preset", "seeds", "out", "resume", "config", "wandb", "no_progress", "distributed",
             "controls", "cpu_devices", "compile_cache", "no_compile_cache", "compile_ahead")

# The environment variable that sets the CLI's compilation cache directory ("" turns it off).
COMPILE_CACHE_ENV = "SWIL_COMPILE_CACHE"


def compile_cache_dir(flag: Optional[str], off: bool,
                      environ: Optional[dict[str, str]] = None) -> Optional[str]:
  """The persistent compilation cache directory of a CLI run, or None for none.

  In order: --no-compile-cache (`off`): none; --compile-cache DIR (`flag`); $SWIL_COMPILE_CACHE
  ("" for none); $JAX_COMPILATION_CACHE_DIR, JAX's own variable (the directory JAX already
  reads it from); else $XDG_CACHE_HOME/swil_jax/jax, ~/.cache/swil_jax/jax without it. An
  entry is keyed by the program, the compile options, the XLA flags and the jax/XLA
  versions, so a hit is the program compiling would have made (tests/conftest.py, whose
  cache the suite's CLI runs use through $SWIL_COMPILE_CACHE).
  """
  environ = os.environ if environ is None else environ
  if off:
    return None
  if flag is not None:
    if not flag:
      raise ConfigError("--compile-cache needs a directory (--no-compile-cache turns it off)")
    return flag
  if COMPILE_CACHE_ENV in environ:
    return environ[COMPILE_CACHE_ENV] or None
  if environ.get("JAX_COMPILATION_CACHE_DIR"):
    return environ["JAX_COMPILATION_CACHE_DIR"]
  base = environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
  return os.path.join(base, "swil_jax", "jax")


def trace_cache_dir(compile_cache: Optional[str]) -> Optional[str]:
  """The CLI's trace cache (train(trace_cache=), swil_jax/tracecache.py): the directory
  `swil_jax-traces` inside the compilation cache's, on and off with it."""
  return os.path.join(compile_cache, "swil_jax-traces") if compile_cache else None


def use_compile_cache(directory: Optional[str]) -> None:
  """Points JAX's persistent compilation cache at `directory` (None: no persistent cache),
  caching every program however short its compile and however small (tests/conftest.py's
  settings: a run's many small programs add up). A cache this process already opened in
  another directory is closed first (`reset_cache`), so the new one takes effect."""
  import jax
  from jax.experimental.compilation_cache import compilation_cache
  if jax.config.jax_compilation_cache_dir != directory:
    jax.config.update("jax_compilation_cache_dir", directory)
    compilation_cache.reset_cache()
  if directory is not None:
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)


def config_from_args(ns: argparse.Namespace) -> TrainConfig:
  """The run's config from the parsed command line: `presets.resolve` of --preset, --config
  and the config flags given (ConfigError for an unknown preset, an env given as one)."""
  flat = {k: v for k, v in vars(ns).items() if k not in _CLI_ONLY}
  return presets.resolve(preset=ns.preset, config_file=ns.config, overrides=unflatten(flat))


def resume_cpu_devices(given: Optional[int], stored: Any, out: str) -> Optional[int]:
  """The --cpu-devices of a resume of `out`: the stored one (config.json) when none is given;
  ConfigError for another (another device split rounds floats otherwise: not the same run)."""
  if stored is not None and (isinstance(stored, bool) or not isinstance(stored, int)):
    raise ConfigError(f"--resume: cannot read {Path(out) / 'config.json'}: cpu_devices is "
                      f"{stored!r}, not a device count")
  if given is None or given == stored:
    return stored
  if stored is None:
    raise ConfigError(f"--resume: {out} was started without --cpu-devices (one device on all "
                      f"cores); drop --cpu-devices {given}")
  raise ConfigError(f"--resume: {out} was started with --cpu-devices {stored}; resume it with "
                    f"--cpu-devices {stored} or without the flag (the stored count), not {given}")


def main(argv: Optional[Sequence[str]] = None) -> int:
  parser = build_parser()
  ns = parser.parse_args(argv)
  try:
    sharding.maybe_initialize_distributed(force=ns.distributed)
  except (ValueError, RuntimeError) as e:
    parser.exit(2, f"error: {e}\n")
  try:
    if ns.resume:
      if not ns.out:
        raise ConfigError("--resume needs --out (the run directory to continue)")
      argv_list = list(sys.argv[1:] if argv is None else argv)
      # A larger --total_steps is the one override: it continues the run to that budget.
      extra = [k for k in vars(ns) if k not in _CLI_ONLY and k != "total_steps"]
      extra += [k for k in ("preset", "config", "controls") if getattr(ns, k) is not None]
      extra += ["seeds"] if any(a.split("=")[0] == "--seeds" for a in argv_list) else []
      if extra:
        raise ConfigError(f"--resume continues {ns.out} with its stored config.json; drop "
                          f"{', '.join('--' + k for k in extra)}")
      cfg_path = Path(ns.out) / "config.json"
      if not cfg_path.exists():
        raise ConfigError(f"--resume: {cfg_path} does not exist (nothing to resume)")
      try:
        stored = json.loads(cfg_path.read_text())
        # A given --total_steps replaces the stored one; train() checks it is not smaller.
        given = {"total_steps": ns.total_steps} if "total_steps" in vars(ns) else {}
        cfg, seeds = config_from_dict(dict(stored["config"], **given)), int(stored["seeds"])
        reward_factors = stored.get("reward_factors")   # train(reward_factors=...) runs
        env_reward_factors = stored.get("env_reward_factors")
      except (OSError, ValueError, KeyError, TypeError) as e:
        if isinstance(e, ConfigError):
          raise
        raise ConfigError(f"--resume: cannot read {cfg_path}: {type(e).__name__}: {e}")
      ns.cpu_devices = resume_cpu_devices(ns.cpu_devices, stored.get("cpu_devices"), ns.out)
    else:
      cfg = config_from_args(ns)
      seeds, reward_factors, env_reward_factors = ns.seeds, None, None
      if ns.controls is not None:
        reward_factors, env_reward_factors = config_lib.control_arms(ns.controls)
    if ns.cpu_devices is not None:
      try:
        cpu_devices.use(ns.cpu_devices, seeds * len(reward_factors or [1]))
      except ValueError as e:
        raise ConfigError(str(e))
    cache = compile_cache_dir(ns.compile_cache, ns.no_compile_cache)
  except ConfigError as e:   # train() validates the config (a ConfigError exits 2 below)
    parser.exit(2, f"error: {e}\n")
  from swil_jax.checkpoint import CheckpointError, DiskFull
  from swil_jax.demos import DemoError
  from swil_jax.runlog import breakdown_text, resume_command
  use_compile_cache(cache)
  try:
    result = train_lib.train(cfg, seeds=seeds, reward_factors=reward_factors,
                             env_reward_factors=env_reward_factors, out_dir=ns.out,
                             resume=ns.resume, cpu_devices=ns.cpu_devices,
                             progress=not ns.no_progress, wandb=ns.wandb,
                             trace_cache=trace_cache_dir(cache),
                             compile_ahead=ns.compile_ahead)
  except (ConfigError, FileExistsError, DemoError, CheckpointError) as e:
    parser.exit(2, f"error: {e}\n")
  except train_lib.TrainingDiverged as e:
    print(f"error: {e}", file=sys.stderr)
    return 3
  except DiskFull as e:   # exit codes: docs/cluster.md
    started = ns.out and (Path(ns.out) / "config.json").exists()
    # One write, on a line of its own: orbax's threads may still print tracebacks.
    sys.stderr.write(f"\nerror: {e}\nfree space, then " + (
        f"continue with: {resume_command(ns.out)}\n" if started else
        "run the same command again\n"))
    return 4
  except preempt.TrainingStopped as e:
    sys.stderr.write(f"\n{e}\n")
    return e.exit_code
  summary = {"eval_return_mean_per_seed": result.eval_returns.mean(axis=1).tolist()}
  if result.normalized_return is not None:
    summary["normalized_return_per_seed"] = result.normalized_return.tolist()
  if reward_factors is not None:   # the per-seed lists split by arm
    summary["arms"] = config_lib.split_arms(summary, reward_factors, env_reward_factors, seeds)
  if result.time is not None:   # where the wall time went (summary.json: time_breakdown)
    print(f"time: {breakdown_text(result.time)}", file=sys.stderr)
  print(json.dumps(summary))
  return 0


if __name__ == "__main__":
  sys.exit(main())

"""README's results table, rendered from the committed result files in experiments/results/.

  python experiments/results_table.py --markdown           # print the table
  python experiments/results_table.py --readme README.md   # rewrite it between the markers

One row per result that README shows: the env, the run, the normalized returns per seed
(final deterministic eval return / the demos' return), the verdict against the bars the
file records, and the command, device and commit that produced it. Everything in a row is
read from its file (a summary JSON's `command`, `device`, `commit(s)` fields; a run
directory's `provenance.json` where its summary.json has none), so the table changes only
when a result file does. tests/test_results_table.py fails when README's copy differs from
this rendering.

Standard library only: it reads JSON and imports nothing of swil_jax.
"""
import argparse
import json
import shlex
import sys
from pathlib import Path
from typing import Callable, Optional

RESULTS = Path(__file__).resolve().parent / "results"
README_START = "<!-- results-table:start -->"
README_END = "<!-- results-table:end -->"
README_COMMAND = "python experiments/results_table.py --readme README.md"
# Options that name a scratch directory of the machine that ran a script: they do not change
# the result, so the table's commands leave them out.
LOCAL_OPTIONS = ("--work", "--results", "--out")
# experiments/common.CHECK_VARIANT, the defaults' name in a check file (a check of any other
# variant names it in its row); tests/test_results_table.py keeps the two equal
CHECK_VARIANT = "authors-unit-weight-relabel-spectral-norm"
ARM_NAMES = {"swil": "SWIL", "zero": "zeroed", "flipped": "flipped", "sac": "SAC",
             "potential": "SWIL", "potential-zero": "zeroed", "potential-flipped": "flipped"}
BASELINE_NAMES = {"airl": "AIRL", "bc": "BC", "dac": "DAC", "gail": "GAIL",
                  "gail-ppo": "GAIL on PPO", "gail-sn": "GAIL-SN", "pwil": "PWIL"}


def _load(rel: str) -> dict:
  return json.loads((RESULTS / rel).read_text())


def command_text(command: str) -> str:
  """A recorded command as a user runs it: `python` in front of a script path, the
  scratch-directory options (LOCAL_OPTIONS) dropped."""
  words, out = shlex.split(command), []
  skip = False
  for w in words:
    if skip:
      skip = False
      continue
    if w in LOCAL_OPTIONS:
      skip = True
      continue
    if any(w.startswith(o + "=") for o in LOCAL_OPTIONS):
      continue
    out.append(w)
  if out and out[0].endswith(".py"):
    out.insert(0, "python")
  return " ".join(out)


def device_text(device: str) -> str:
  return "CPU" if device == "cpu" else device


def per_seed(values: list) -> str:
  # +0.0 turns a rounded -0.00 into 0.00
  return " / ".join(f"{round(v, 2) + 0.0:.2f}" for v in values)


def _arms_text(arms: dict, order: tuple) -> str:
  return ", ".join(f"{ARM_NAMES[a]} {per_seed(arms[a]['normalized_per_seed'])}"
                   for a in order if a in arms)


def _commits(commits: list) -> str:
  return ", ".join(sorted({c[:7] for c in commits if c}))


def _row(env: str, run: str, result: str, verdict: str, command: str, device: str,
         commit: str, data: str) -> list:
  return [env, run, result, verdict, f"`{command}`" if command else "-", device, commit,
          f"`{data}`"]


def main_job(rel_dir: str, run: str) -> Callable[[], list]:
  """A run directory of `python -m swil_jax.train` (summary.json, provenance.json)."""
  def render() -> list:
    s, p = _load(f"{rel_dir}/summary.json"), _load(f"{rel_dir}/provenance.json")
    arms = s.get("arms") or {"swil": {"normalized_return_per_seed":
                                      s["normalized_return_per_seed"]}}
    result = ", ".join(f"{ARM_NAMES[a]} {per_seed(v['normalized_return_per_seed'])}"
                       for a, v in arms.items())
    env = _load(f"{rel_dir}/config.json")["config"]["env"]["name"]
    return _row(env, run, result, "-", p["command"], device_text(s["device"]), p["commit"][:7],
                f"{rel_dir}/")
  return render


def probe_check(rel: str, run: str) -> Callable[[], list]:
  """experiments/probe_check.py's JSON: each arm with its bar (`threshold`, `passes`)."""
  def render() -> list:
    d = _load(rel)
    arms = d["arms"]
    swil = next(a for a in arms if ARM_NAMES[a] == "SWIL")
    controls = [a for a in arms if a != swil]
    ok = arms[swil]["passes"] and not any(arms[a]["passes"] for a in controls)
    verdict = (f"{'passes' if ok else 'fails'} (SWIL >= {arms[swil]['threshold']:.2f}, "
               f"controls below it)")
    return _row(d["env"], run, _arms_text(arms, tuple(arms)), verdict,
                command_text(d["command"]), device_text(d["device"]), d["commit"][:7], rel)
  return render


def budget_text(d: dict) -> str:
  """A run's budget from its recorded config: seeds (which, when not from 0), env steps,
  envs, the learner's update ratio and nets (SAC's; PPO's policy and value nets for a PPO
  learner) and the replay capacity."""
  cfg = d["config"]
  nets = lambda widths: "x".join(map(str, widths))
  learner = (f"PPO, policy {nets(cfg['sac']['policy_hidden'])}, value "
             f"{nets(cfg['ppo']['value_hidden'])}" if cfg["algo"] == "gail-ppo" else
             f"UTD {cfg['utd_ratio']:g}, SAC nets {nets(cfg['sac']['q_hidden'])}")
  # the replay of an off-policy learner (PPO keeps none; BC trains on the demos alone)
  replay = ("" if cfg["algo"] in ("gail-ppo", "bc") else
            f", replay {cfg['buffer_size'] // 1000}k")
  seeds = (f"{d['seeds']} seeds" if not cfg.get("seed") else
           f"{d['seeds']} seeds ({cfg['seed']}-{cfg['seed'] + d['seeds'] - 1})")
  return (f"{seeds}, {round(d['env_steps'], -3) // 1000}k env steps, "
          f"{cfg['num_envs']} envs, {learner}{replay}")


def check_bars(d: dict) -> str:
  """The bars a check summary records (`criteria`, `against_reference.criteria`)."""
  c, r = d["criteria"], d["against_reference"]["criteria"]
  return (f"the check: SWIL's mean >= {c['swil_mean_at_least']:.2f} with both controls <= "
          f"{c['controls_at_most']:.2f}; vs SAC: SWIL's mean >= "
          f"{r['swil_over_sac_at_least']:g} x SAC's, both controls <= "
          f"{r['controls_at_most']:.2f} and below {r['controls_below_swil_times']:g} x SWIL's")


def imitation_check(rel: str) -> Callable[[], list]:
  """experiments/imitation_check.py's check summary: the 4 arms, the check's verdict
  (`passed`) and the verdict against the SAC reference (`against_reference.passed`)."""
  def render() -> list:
    d = _load(rel)
    word = lambda ok: "passes" if ok else "fails"
    verdict = f"check {word(d['passed'])}, vs SAC {word(d['against_reference']['passed'])}"
    # the arms' programs, as their cells record them (a check may join two programs' cells)
    runs = {(_load(f"imitation/{a['cell']}.json").get("one_program") or {}).get("run", a["cell"])
            for a in d["arms"].values()}
    programs = "one program" if len(runs) == 1 else f"{len(runs)} programs of the same seeds"
    variant = "" if d["variant"] == CHECK_VARIANT else f" (variant `{d['variant']}`)"
    return _row(d["env"], f"the imitation check{variant}, 4 arms in {programs}: {budget_text(d)}",
                _arms_text(d["arms"], ("swil", "zero", "flipped", "sac")), verdict,
                command_text(d["command"]), device_text(d["device"]),
                _commits(d["commits"]), rel)
  render.bars = lambda: check_bars(_load(rel))
  return render


def cells(rels: list, data: str, run: str, verdict: str) -> Callable[[], list]:
  """imitation_check.py cells run as one program (one JSON per arm, the same command)."""
  def render() -> list:
    ds = [_load(r) for r in rels]
    result = ", ".join(f"{ARM_NAMES[d['arm']]} {per_seed(d['normalized_per_seed'])}"
                       for d in ds)
    return _row(ds[0]["env"], f"{run}: {budget_text(ds[0])}", result, verdict, command_text(ds[0]["command"]),
                device_text(ds[0]["device"]), _commits([d["commit"] for d in ds]), data)
  return render


def cut_run(rel: str, run_name: str, run: str, verdict: str, command: str,
            commit: str) -> Callable[[], list]:
  """One run of a run_curves.py JSON (`rel`): a run a time limit cut before its end, so
  its mean over the last evaluations stands in for a final one; its command and commit
  given here (a cut run leaves no cell with its provenance)."""
  def render() -> list:
    r = next(x for x in _load(rel)["runs"] if x["run"] == run_name)
    (arm, c), = r["arms"].items()
    tail, final = c["last_evals"], c["evaluations"][-1]
    result = (f"mean of the last {tail['n']} evals ({tail['env_steps'][0] // 1000}k-"
              f"{tail['env_steps'][-1] // 1000}k): {per_seed(tail['mean_per_seed'])}; at "
              f"{final['env_steps'] // 1000}k: {per_seed(final['normalized_per_seed'])}")
    budget = (f"{r['seeds']} seeds, {r['num_envs']} envs, replay "
              f"{r['buffer_size'] // 1000}k, cut at {r['env_steps_reached'] // 1000}k of "
              f"{r['total_steps'] // 1000}k env steps")
    return _row(r["env"], f"{run}: {budget}", result, verdict, command,
                device_text(r["device"]), commit, rel)
  return render


def baseline(rel: str) -> Callable[[], list]:
  """An imitation_check.py baseline cell (`--variants baseline-ALGO --arms swil`)."""
  def render() -> list:
    d = _load(rel)
    budget = (f"{d['config']['bc']['num_steps'] // 1000}k gradient steps, {d['seeds']} seeds"
              if d["algo"] == "bc" else budget_text(d))
    return _row(d["env"], f"{BASELINE_NAMES[d['algo']]} (baseline): {budget}",
                per_seed(d["normalized_per_seed"]), "-", command_text(d["command"]),
                device_text(d["device"]), d["commit"][:7], rel)
  return render


def _mean_at(entry: dict, norm: float) -> dict:
  """{env steps: mean over seeds of eval return / norm} where every seed has a value."""
  return {p["env_steps"]: sum(p["eval_return"]) / len(p["eval_return"]) / norm
          for p in entry["curve"] if len(p["eval_return"]) == len(entry["seeds"])}


# bench_sac_vs_brax: the ratio is read at evals where Brax's SAC is past this fraction of the
# demos' return (before that both are near 0 and the ratio is noise).
SAC_RATIO_FROM = 0.05
SAC_PARITY = 0.9


def sac_vs_brax(rel: str, env: str) -> Callable[[], list]:
  """experiments/bench_sac_vs_brax.py's JSON: our SAC (its defaults) and Brax's SAC at the
  same settings, the final evals and ours / Brax's mean at every shared eval step."""
  def render() -> list:
    d = _load(rel)
    ours, brax = d["entries"][f"{env}/ours/defaults"], d["entries"][f"{env}/brax"]
    norm = d["demo_return"][env]
    o, b = _mean_at(ours, norm), _mean_at(brax, norm)
    steps = sorted(x for x in o if x in b and b[x] > SAC_RATIO_FROM)
    ratios = [o[x] / b[x] for x in steps]
    last = lambda e: [v / norm for v in e["curve"][-1]["eval_return"]]
    cfg = ours["config"]
    run = (f"our SAC vs Brax's SAC, the same settings: {len(ours['seeds'])} + "
           f"{len(brax['seeds'])} seeds, {round(ours['curve'][-1]['env_steps'], -3) // 1000}k "
           f"env steps, {cfg['num_envs']} envs, UTD {cfg['utd_ratio']:g}, nets "
           f"{'x'.join(map(str, cfg['sac']['q_hidden']))}")
    result = f"ours {per_seed(last(ours))}, Brax {per_seed(last(brax))}"
    verdict = ("-" if not ratios else
               f"ours / Brax {min(ratios):.2f}-{max(ratios):.2f} over {len(ratios)} evals: "
               f"{'parity' if min(ratios) >= SAC_PARITY else 'below'} ({SAC_PARITY:g})")
    runs = ours["runs"] + brax["runs"]
    return _row(env, run, result, verdict, command_text(ours["runs"][0]["command"]),
                device_text(runs[0]["device"]), _commits([r["commit"] for r in runs]), rel)
  return render


# The rows of README's table, in order.
ROWS: list[Callable[[], list]] = [
    main_job("main_job_probe/probe", "the main job: SWIL, `--preset probe`, 1 seed"),
    main_job("main_job_probe_controls", "the main job with `--controls`, one program"),
    probe_check("probe_check_point_goal_cpu_one_program.json",
                "SWIL's learning check (`probe.swil_check_config`), 3 arms in one program, "
                "2 seeds (tests/test_learning_check.py adds SAC on the env reward as a "
                "fourth arm)"),
    *[imitation_check(f"imitation_check_{env}_cpu.json")
      for env in ("hopper", "walker2d", "ant", "halfcheetah")],
    imitation_check(f"imitation_check_hopper_cpu_{CHECK_VARIANT}_utd1-300k-h64-s2.json"),
    imitation_check(f"imitation_check_hopper_cpu_{CHECK_VARIANT}_utd1-300k-h64-b1000k.json"),
    imitation_check(f"imitation_check_walker2d_cpu_{CHECK_VARIANT}_utd1-300k-h64-s2.json"),
    imitation_check(f"imitation_check_walker2d_cpu_{CHECK_VARIANT}_utd1-300k-h64-b1000k.json"),
    imitation_check(f"imitation_check_ant_gpu_{CHECK_VARIANT}_utd1-1000k-e16-b1000k.json"),
    imitation_check(f"imitation_check_ant_gpu_{CHECK_VARIANT}_utd1-1000k-e16-b1000k-s3.json"),
    imitation_check("imitation_check_halfcheetah_gpu_authors-unit-weight-relabel-spectral-norm"
                    "_utd1-220k-e16.json"),
    cells([f"imitation/humanoid_authors-unit-weight_{a}_utd1-60k-h64.json"
           for a in ("swil", "zero", "sac")],
          "imitation/humanoid_authors-unit-weight_{swil,zero,sac}_utd1-60k-h64.json",
          "SWIL (variant `authors-unit-weight`), zeroed and SAC in one program", "no bar (no flipped arm)"),
    cut_run("humanoid_potential_curves_gpu.json",
            "humanoid_defaults-potential-std-nf_swil_utd1-1000k-e16-b1000k",
            "SWIL with humanoid's preset (variant `defaults-potential-std-nf`), SWIL's arm "
            "alone, UTD 1, SAC nets 256x256",
            "no bar (no controls or SAC in this program; in a 500k program at 16 envs: "
            "zeroed 0.05 / 0.01, SAC 0.82 / 0.86)",
            "python experiments/imitation_check.py --env humanoid --variants "
            "defaults-potential-std-nf --arms swil --hidden 256 --steps 1000000 --buffer "
            "1000000 --eval-every 100000",
            "316c40a"),
    cut_run("humanoid_potential_curves_gpu.json",
            "humanoid_cli-potential-std-nf_seeds5_1000k-e128-b1000k",
            "SWIL with humanoid's preset reward at 128 envs, the CLI", "no bar (SWIL alone)",
            "python -m swil_jax.train --env humanoid --seeds 5 --num_envs 128", "a386999"),
    *[baseline(f"imitation/hopper_baseline-{algo}_swil_utd1-300k-h64.json")
      for algo in ("dac", "gail-sn", "gail", "gail-ppo", "pwil", "bc", "airl")],
    baseline("imitation/ant_baseline-dac_swil_utd1-300k-h64.json"),
    baseline("imitation/halfcheetah_baseline-dac_swil_utd1-80k-h64.json"),
    *[sac_vs_brax("bench_sac_vs_brax_cpu.json", env) for env in ("hopper", "halfcheetah")],
    *[sac_vs_brax("bench_sac_vs_brax_gpu.json", env) for env in ("walker2d", "ant")],
]
HEADER = ["env", "run", "normalized return per seed", "verdict", "command", "device",
          "commit", "data (experiments/results/)"]


def markdown_table() -> str:
  """README's results table, between README_START and README_END (exclusive)."""
  def cell(text: str) -> str:
    return text.replace("|", "\\|")

  lines = [f"<!-- generated from experiments/results/ by `{README_COMMAND}`; "
           "do not edit by hand -->",
           "| " + " | ".join(HEADER) + " |", "|" + "---|" * len(HEADER)]
  for render in ROWS:
    lines.append("| " + " | ".join(cell(c) for c in render()) + " |")
  bars = sorted({r.bars() for r in ROWS if hasattr(r, "bars")})
  lines += ["", "Bars of the imitation check, as its files record them: " + "; or ".join(bars)
            + "."]
  return "\n".join(lines) + "\n"


def readme_with_table(text: str) -> str:
  """`text` (README.md) with the part between its results-table markers regenerated."""
  start, end = text.find(README_START), text.find(README_END)
  if start < 0 or end < start:
    raise ValueError(f"README has no {README_START} ... {README_END} markers")
  return text[:start + len(README_START)] + "\n" + markdown_table() + text[end:]


def main(argv: Optional[list] = None) -> int:
  p = argparse.ArgumentParser(prog="python experiments/results_table.py",
                              description="README's results table, from experiments/results/.")
  g = p.add_mutually_exclusive_group(required=True)
  g.add_argument("--markdown", action="store_true", help="print the table")
  g.add_argument("--readme", metavar="PATH", help="rewrite the table of PATH between its markers")
  ns = p.parse_args(argv)
  if ns.markdown:
    print(markdown_table(), end="")
    return 0
  path = Path(ns.readme)
  text = path.read_text()
  try:
    new = readme_with_table(text)
  except ValueError as e:
    print(f"error: {path}: {e}", file=sys.stderr)
    return 2
  if new != text:
    path.write_text(new)
  print(f"{path}: results table {'updated' if new != text else 'already current'}")
  return 0


if __name__ == "__main__":
  sys.exit(main())

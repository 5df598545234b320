"""experiments/ is a package of user scripts: each imports common.py and swil_jax, never another
script nor a sys.path entry; each runs as `python experiments/<script>.py` and as
`python -m experiments.<script>`; experiments/README.md lists each with its command, what it
writes and its cost; envs and algorithms come from swil_jax's tables, not from lists typed in
a script."""
import ast
import os
import subprocess
import sys
from pathlib import Path

import pytest

from swil_jax import config

ROOT = Path(__file__).resolve().parent.parent
EXPERIMENTS = ROOT / "experiments"
SCRIPTS = sorted(p for p in EXPERIMENTS.glob("*.py") if p.name != "__init__.py")
SHELL = sorted(EXPERIMENTS.glob("*.sh"))


def test_no_script_edits_the_import_path():
  for path in SCRIPTS:
    text = path.read_text()
    assert "sys.path" not in text and "meta_path" not in text, path.name


def test_scripts_import_common_and_no_other_script():
  names = {p.stem for p in SCRIPTS}
  for path in SCRIPTS:
    for node in ast.walk(ast.parse(path.read_text())):
      if isinstance(node, ast.Import):
        imported = [a.name for a in node.names]
      elif isinstance(node, ast.ImportFrom):
        imported = ([a.name for a in node.names] if node.level or node.module == "experiments"
                    else [node.module])
      else:
        continue
      assert not (set(imported) & (names - {"common"})), (path.name, imported)


def test_every_script_imports_as_a_module_of_the_package():
  code = ("import importlib, pkgutil, experiments\n"
          "for m in pkgutil.iter_modules(experiments.__path__):\n"
          "  assert importlib.import_module('experiments.' + m.name).__package__ == 'experiments'\n"
          "print(len(list(pkgutil.iter_modules(experiments.__path__))))")
  out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True,
                       env=dict(os.environ, JAX_PLATFORMS="cpu"), timeout=300)
  assert out.returncode == 0, out.stderr[-3000:]
  assert int(out.stdout.split()[-1]) == len(SCRIPTS)


def test_a_script_runs_by_its_path_and_as_a_module():
  for argv in (["experiments/probe_variants.py", "--help"],
               ["-m", "experiments.probe_variants", "--help"]):
    out = subprocess.run([sys.executable, *argv], cwd=ROOT, capture_output=True, text=True,
                         env=dict(os.environ, JAX_PLATFORMS="cpu"), timeout=300)
    assert out.returncode == 0, (argv, out.stderr[-3000:])
    assert "usage:" in out.stdout


def test_readme_lists_every_script_with_its_command_output_and_costs():
  rows = {}
  for line in (EXPERIMENTS / "README.md").read_text().splitlines():
    cells = [c.strip() for c in line.strip().strip("|").split(" | ")]
    if line.startswith("| `") and len(cells) == 5:
      rows[cells[0].strip("`")] = cells
  for path in [p for p in SCRIPTS if p.name != "common.py"] + SHELL:
    assert path.name in rows, f"experiments/README.md has no row for {path.name}"
    name, command, writes, cpu, gpu = rows[path.name]
    assert path.stem in command and writes and cpu and gpu, rows[path.name]


def _string_lists(tree):
  for node in ast.walk(tree):
    if isinstance(node, (ast.Tuple, ast.List, ast.Set)) and len(node.elts) >= 3 and all(
        isinstance(e, ast.Constant) and isinstance(e.value, str) for e in node.elts):
      yield node.lineno, {e.value for e in node.elts}


def test_no_script_types_out_the_envs_or_the_algorithms():
  """A literal list of 3 or more env names or algorithm names is a copy of the tables that
  will go stale. results_table.py picks README's rows (which envs and baselines it shows, in
  its order) and reads nothing of swil_jax by design."""
  envs, algos = set(config.ENV_NAMES), set(config.ALGORITHMS)
  for path in SCRIPTS:
    if path.name == "results_table.py":
      continue
    for line, values in _string_lists(ast.parse(path.read_text())):
      assert not (values <= envs or values <= algos), f"{path.name}:{line}: {sorted(values)}"


def test_an_envs_own_budget_names_its_unsuffixed_check_summary():
  """The check at an env's ENV_STEPS budget (halfcheetah's 80k, hopper's 300k) is that env's
  imitation_check_<env>_<platform>.json, which README's table reads; another budget or
  variant gets a suffix."""
  from experiments import common, imitation_check as ic
  name = lambda env, variant, tag: ic.summary_path(Path("r"), env, "cpu", variant, tag).name
  v = common.CHECK_VARIANT
  assert name("halfcheetah", v, "_utd1-80k-h64") == "imitation_check_halfcheetah_cpu.json"
  assert name("hopper", v, "_utd1-300k-h64") == "imitation_check_hopper_cpu.json"
  assert (name("halfcheetah", v, "_utd1-300k-h64")
          == f"imitation_check_halfcheetah_cpu_{v}_utd1-300k-h64.json")
  assert (name("hopper", "unit-absorbing", "_utd1-300k-h64")
          == "imitation_check_hopper_cpu_unit-absorbing_utd1-300k-h64.json")


def test_a_checks_replay_and_seeds_tag_its_files_and_reach_its_config():
  """--buffer sets the runs' replay capacity and --seed their first seed; either, when not
  the default (the cpu preset's 100k, seed 0), tags the cells, so that a check with a 1M
  replay or another set of seeds never overwrites the env's own check."""
  import argparse
  from experiments import common, imitation_check as ic
  a = argparse.Namespace(backend="mjx", steps=1_000_000, eval_every=100_000, seed=0, utd=1.0,
                         num_envs=16, hidden=256, buffer=None)
  assert ic.budget_tag(a) == "_utd1-1000k-e16"
  assert common.variant_config("ant", common.CHECK_VARIANT, "sac", a).buffer_size == 100_000
  a.buffer = 1_000_000
  assert ic.budget_tag(a) == "_utd1-1000k-e16-b1000k"
  cfg = common.variant_config("ant", common.CHECK_VARIANT, "sac", a)
  assert (cfg.buffer_size, cfg.num_envs, cfg.sac.q_hidden) == (1_000_000, 16, (256, 256))
  h = argparse.Namespace(steps=300_000, seed=2, utd=1.0, num_envs=None, hidden=64)
  assert ic.budget_tag(h) == "_utd1-300k-h64-s2"
  assert common.variant_config("hopper", common.CHECK_VARIANT, "swil",
                               argparse.Namespace(backend="mjx", eval_every=25_000,
                                                  **vars(h))).seed == 2
  assert (ic.summary_path(Path("r"), "hopper", "cpu", common.CHECK_VARIANT,
                          ic.budget_tag(h)).name
          == f"imitation_check_hopper_cpu_{common.CHECK_VARIANT}_utd1-300k-h64-s2.json")


def test_the_check_variant_is_the_defaults():
  """The check's configuration (common.CHECK_VARIANT on the authors' preset at the check's
  sizes) has config.py's own SWIL settings: disc, reward and SAC's update rules, so that
  the check measures what `python -m swil_jax.train --env ENV` runs."""
  import argparse
  from experiments import common
  from swil_jax import config
  a = argparse.Namespace(backend="mjx", steps=300_000, eval_every=25_000, seed=0, utd=1.0,
                         num_envs=None, hidden=None)
  cfg = common.variant_config("hopper", common.CHECK_VARIANT, "swil", a)
  defaults = config.TrainConfig()
  assert cfg.disc == defaults.disc
  assert cfg.reward == defaults.reward
  for field in ("alpha_lr", "policy_delay", "policy_lr", "q_lr", "discount", "tau"):
    assert getattr(cfg.sac, field) == getattr(defaults.sac, field), field
  assert cfg.utd_ratio == defaults.utd_ratio


def test_an_env_preset_holds_the_variant_its_checks_ran():
  """`--env humanoid` (presets.resolve) has the SWIL and SAC settings of the variant that
  humanoid's checks ran (common.env_variant); an env without its own keeps the defaults'."""
  import argparse
  from experiments import common
  from swil_jax import presets
  a = argparse.Namespace(backend="mjx", steps=300_000, eval_every=25_000, seed=0, utd=1.0,
                         num_envs=None, hidden=None)
  for env in ("humanoid", "hopper"):
    cfg = common.variant_config(env, common.env_variant(env), "swil", a)
    preset = presets.resolve(env=env)
    assert (cfg.disc, cfg.reward) == (preset.disc, preset.reward), env
    for field in ("alpha_lr", "policy_delay", "policy_lr", "q_lr", "discount", "tau"):
      assert getattr(cfg.sac, field) == getattr(preset.sac, field), (env, field)
  humanoid = presets.resolve(env="humanoid")
  assert (humanoid.num_envs, humanoid.buffer_size, humanoid.reward.form,
          humanoid.disc.bounded) == (16, 1_000_000, "potential", False)
  assert presets.resolve(env="hopper").reward.form == "replacement"


def test_run_curves_reads_arms_and_a_cut_run(tmp_path):
  """experiments/run_curves.py: per arm (run a * seeds + j is arm a, seed j) the normalized
  returns at each evaluation and the mean of the last n, from a run a time limit cut (no
  summary.json)."""
  import json
  from experiments import run_curves
  run = tmp_path / "run"
  run.mkdir()
  (run / "config.json").write_text(json.dumps({
      "config": {"env": {"name": "hopper"}, "num_envs": 16, "algo": "swil"}, "seeds": 2,
      "reward_factors": [1.0, 0.0]}))
  lines = [{"env_steps": 100, "chunk_seconds": 1.5},
           {"env_steps": 200, "chunk_seconds": 2.0,
            "normalized_return_per_seed": [0.2, 0.4, 0.0, 0.1],
            "train_episode_length_per_seed": [10, 20, 5, 6]},
           {"env_steps": 300, "chunk_seconds": 2.5,
            "normalized_return_per_seed": [0.6, 0.8, 0.1, 0.1]}]
  (run / "metrics.jsonl").write_text("".join(json.dumps(m) + "\n" for m in lines))
  out = tmp_path / "c.json"
  run_curves.main([str(run), "--out", str(out), "--last", "2"])
  r = json.loads(out.read_text())["runs"][0]
  assert (r["env_steps_reached"], r["finished"], r["chunk_seconds"]) == (300, False, 6.0)
  swil, zero = r["arms"]["swil"], r["arms"]["zero"]
  assert [e["normalized_per_seed"] for e in swil["evaluations"]] == [[0.2, 0.4], [0.6, 0.8]]
  assert swil["evaluations"][0]["train_episode_length"] == [10, 20]
  assert swil["last_evals"]["mean_per_seed"] == [0.4, 0.6] and swil["last_evals"]["mean"] == 0.5
  assert zero["last_evals"]["mean_per_seed"] == [0.05, 0.1]
  # one arm's copy (its lines hold its own seeds) under the program's config.json
  (run / "metrics.jsonl").write_text(json.dumps(
      {"env_steps": 300, "normalized_return_per_seed": [0.6, 0.8]}) + "\n")
  run_curves.main([str(run), "--out", str(out)])
  arms = json.loads(out.read_text())["runs"][0]["arms"]
  assert list(arms) == ["swil"] and arms["swil"]["last_evals"]["mean_per_seed"] == [0.6, 0.8]


@pytest.mark.parametrize("flag,message", [
    (["--buffer", "0"], "--buffer must be >= 1 transition, got 0"),
    (["--checkpoint-every", "-5"], "--checkpoint-every must be >= 0 env steps"),
])
def test_a_checks_bad_budget_is_refused_by_name(flag, message):
  r = subprocess.run([sys.executable, "experiments/imitation_check.py", "--env", "hopper",
                      *flag], capture_output=True, text=True, cwd=ROOT)
  assert r.returncode == 2
  assert message in r.stderr


def test_a_stopped_check_exits_with_trains_code_and_writes_no_cell(tmp_path, monkeypatch,
                                                                   capsys):
  """--checkpoint-every reaches the runs' config; a program that train() stopped on a
  signal (TrainingStopped) exits with its code (0 when the last chunk was checkpointed)
  and leaves no cell JSON, so the same command resumes it instead of skipping it."""
  import argparse
  from experiments import common, imitation_check as ic
  from swil_jax import preempt
  a = argparse.Namespace(backend="mjx", steps=300_000, eval_every=25_000, seed=0, utd=1.0,
                         num_envs=None, hidden=64, buffer=None, seeds=2, checkpoint_every=50_000)
  assert common.variant_config("hopper", common.CHECK_VARIANT, "swil", a).checkpoint_every == 50_000
  assert ic.budget_tag(a) == "_utd1-300k-h64"   # checkpoints change no numbers: no tag
  seen, saved = {}, [True, False]

  def stopped(cfg, **kw):
    seen.update(kw, checkpoint_every=cfg.checkpoint_every)
    raise preempt.TrainingStopped("stopped by SIGTERM", signum=15, chunk=7,
                                  progress_saved=saved.pop(0))
  monkeypatch.setattr(common.train, "train", stopped)
  cells = tmp_path / "imitation"
  for code in (0, 128 + 15):   # checkpointed; not (checkpoint_every=0)
    with pytest.raises(SystemExit) as e:
      ic.run_arms_program("hopper", common.CHECK_VARIANT, ["swil", "zero"], a, cells,
                          tmp_path / "work")
    assert e.value.code == code
  assert seen["checkpoint_every"] == 50_000 and seen["reward_factors"] == [1.0, 0.0]
  err = capsys.readouterr().err
  assert "after chunk 7" in err and "resumes the program from its last checkpoint" in err
  assert not cells.exists() or not list(cells.glob("*.json"))


def test_provenance_takes_the_carried_commit_and_says_whether_the_tree_is_clean(monkeypatch):
  """A device's copy of .git can be older than the tree it runs: $SWIL_COMMIT names the tree's
  commit; without it the commit is git's HEAD. `tree_clean` is git's word on the tracked
  files (a bool here, in a checkout)."""
  import subprocess
  from experiments import common
  head = subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True,
                        cwd=ROOT).stdout.strip()
  if not head:
    import pytest
    pytest.skip("not a git checkout")
  monkeypatch.delenv("SWIL_COMMIT", raising=False)
  p = common.provenance()
  assert p["commit"] == head and isinstance(p["tree_clean"], bool)
  monkeypatch.setenv("SWIL_COMMIT", "b555e4f2a78a558ec0955ad7ff563cba2f66c3b7")
  assert common.provenance()["commit"] == "b555e4f2a78a558ec0955ad7ff563cba2f66c3b7"


def test_bench_sac_vs_brax_pairs_ours_with_brax_at_the_same_settings():
  """experiments/bench_sac_vs_brax.py: an entry made with `--set` is keyed by the settings
  that differ from its env's, and the table sets each of ours beside brax's entry of the
  same env and settings (eval return / demos' return, ratio of the means)."""
  from experiments import bench_sac_vs_brax as b
  settings = b.parse_sets(["num_envs=128", "learning_rate=1e-3"])
  assert settings == {"num_envs": 128, "learning_rate": 0.001}
  # humanoid's own settings tag nothing; a setting equal to the env's own is left out
  assert b.entry_key("humanoid", "ours", "defaults", {"max_replay_size": 1_000_000}) == \
      "humanoid/ours/defaults"
  key = b.entry_key("humanoid", "ours", "q-layer-norm", settings)
  assert key == "humanoid/ours/q-layer-norm@learning_rate=0.001,num_envs=128"
  assert b.split_key(key) == ("humanoid", "ours", "q-layer-norm",
                              "@learning_rate=0.001,num_envs=128")
  tag = b.settings_tag("humanoid", settings)
  assert b.shared_for("humanoid", settings)["max_replay_size"] == 1_000_000
  # 16 envs, prefill 2048: 10 evals after it over 1M steps, whole 16-env iterations
  assert b.eval_every(1_000_000, 11, b.shared_for("humanoid", {})) == 99808

  def entry(points):
    return {"seeds": list(range(len(points[0][1]))), "config": {},
            "curve": [{"env_steps": x, "eval_return": r} for x, r in points]}
  data = {"demo_return": {"humanoid": 1000.0}, "entries": {
      "humanoid/brax": entry([(100, [100.0]), (300, [500.0])]),
      "humanoid/ours/defaults": entry([(200, [200.0, 400.0])]),
      f"humanoid/brax{tag}": entry([(200, [600.0])]),
      key: entry([(200, [300.0])])}}
  rows = b.table(data).splitlines()[2:]
  assert rows == [
      "| humanoid | shared | defaults | 200 | 0.30 (0.20, 0.40) | 0.30 (0.30) | 1.00 |",
      "| humanoid | learning_rate=0.001,num_envs=128 | q-layer-norm | 200 | 0.30 (0.30) | "
      "0.60 (0.60) | 0.50 |"]
  for bad, says in (("num_env=3", "KEY one of"), ("num_envs=1.5", "a positive int"),
                    ("normalize_observations=1", "true or false"), ("tau=x", "not a JSON")):
    r = subprocess.run([sys.executable, "experiments/bench_sac_vs_brax.py", "--env", "humanoid",
                        "--impl", "ours", "--set", bad], capture_output=True, text=True, cwd=ROOT)
    assert r.returncode == 2 and says in r.stderr, (bad, r.stderr)

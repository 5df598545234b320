"""README's results table is generated from experiments/results/ (experiments/results_table.py):
README's copy must be byte-identical to the rendering, and the rendering must follow the files."""
import difflib
import importlib.util
import json
import shutil
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
README = ROOT / "README.md"


def _load_script():
  path = ROOT / "experiments" / "results_table.py"
  spec = importlib.util.spec_from_file_location("_exp_results_table", path)
  module = importlib.util.module_from_spec(spec)
  sys.modules[spec.name] = module
  spec.loader.exec_module(module)
  return module


rt = _load_script()


def test_readme_results_table_is_current():
  text = README.read_text()
  assert 0 <= text.find(rt.README_START) < text.find(rt.README_END), (
      f"README.md lacks the {rt.README_START} / {rt.README_END} markers")
  want = rt.readme_with_table(text)
  diff = "\n".join(difflib.unified_diff(text.splitlines(), want.splitlines(), "README.md",
                                        "generated", lineterm="", n=0))
  assert text == want, ("README.md's results table differs from experiments/results/; "
                        f"regenerate it with: {rt.README_COMMAND}\n" + diff[:3000])


def test_the_table_follows_the_result_files(tmp_path, monkeypatch):
  """A changed figure in a result file changes the table (so README's test goes stale), and
  every row names a command, a device and a commit read from its file."""
  table = rt.markdown_table()
  rows = [r for r in table.splitlines() if r.startswith("| ") and not r.startswith("| env ")]
  assert len(rows) == len(rt.ROWS)
  for row in rows:
    cells = [c.strip() for c in row.strip("|").split(" | ")]
    if cells[2] != "not measured at the current code":
      commits = cells[6].split(", ")
      assert cells[4].startswith("`python ") and cells[5], row
      assert commits and all(len(c) == 7 and int(c, 16) >= 0 for c in commits), row
  assert ("| hopper | the imitation check, 4 arms in one program: 2 seeds, 300k env steps, "
          "16 envs, UTD 1, SAC nets 64x64, replay 100k | SWIL 0.66 / 0.02, zeroed 0.00 / 0.00, "
          "flipped 0.00 / 0.00, SAC 1.18 / 1.09 | check fails, vs SAC fails | "
          "`python experiments/imitation_check.py --env hopper --one-program --cpu-devices 2` "
          "| CPU | 7d9f84b |") in table
  # another set of seeds and another replay are named in the row
  assert ("| hopper | the imitation check, 4 arms in one program: 2 seeds (2-3), 300k env steps, "
          "16 envs, UTD 1, SAC nets 64x64, replay 100k | SWIL 0.81 / 0.81,") in table
  assert ("3 seeds (3-5), 1002k env steps, 16 envs, UTD 1, SAC nets 256x256, replay 1000k | "
          "SWIL 0.58 / 0.44 / 0.41,") in table

  results = tmp_path / "results"
  shutil.copytree(rt.RESULTS, results, ignore=shutil.ignore_patterns("runs", "*.png"))
  monkeypatch.setattr(rt, "RESULTS", results)
  assert rt.markdown_table() == table
  f = results / "imitation_check_hopper_cpu.json"
  d = json.loads(f.read_text())
  d["arms"]["swil"]["normalized_per_seed"][0] = 0.5
  f.write_text(json.dumps(d))
  changed = rt.markdown_table()
  assert "SWIL 0.50 / 0.02" in changed and changed != table
  assert rt.readme_with_table(README.read_text()) != README.read_text()


def test_command_text_drops_scratch_directories():
  assert rt.command_text("experiments/imitation_check.py --work /tmp/a --env ant "
                         "--results=/tmp/b") == "python experiments/imitation_check.py --env ant"
  assert rt.command_text("python -m swil_jax.train --preset probe") == (
      "python -m swil_jax.train --preset probe")
  assert rt.per_seed([-0.001, 0.994]) == "0.00 / 0.99"


def test_the_readme_writer(tmp_path, capsys):
  f = tmp_path / "README.md"
  f.write_text(f"# x\n\n{rt.README_START}\n| stale |\n{rt.README_END}\n\ntail\n")
  assert rt.main(["--readme", str(f)]) == 0
  assert f.read_text() == (f"# x\n\n{rt.README_START}\n{rt.markdown_table()}{rt.README_END}"
                           "\n\ntail\n")
  assert rt.main(["--readme", str(f)]) == 0 and "already current" in capsys.readouterr().out
  f.write_text("no markers\n")
  assert rt.main(["--readme", str(f)]) == 2
  assert "has no <!-- results-table:start -->" in capsys.readouterr().err
  with pytest.raises(SystemExit):
    rt.main([])


def test_the_check_variant_is_common_s():
  """The table names a check's variant unless it is the defaults' (common.CHECK_VARIANT)."""
  from experiments import common
  assert rt.CHECK_VARIANT == common.CHECK_VARIANT

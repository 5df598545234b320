"""Tests for swil_jax.plot on hand-written run directories."""
import json

import numpy as np
import pytest

from swil_jax import plot

pytest.importorskip("matplotlib")
from PIL import Image  # noqa: E402  (matplotlib depends on Pillow)


def _config(env="hopper", backend="positional", algo="swil", num_demos=1, seeds=2, extra=None):
  return {"config": {"env": {"name": env, "backend": backend, "episode_length": 1000,
                             "action_repeat": 1},
                     "algo": algo, "num_demos": num_demos, "subsample": 1,
                     "reward": {"scale": 1.0, "num_atoms": 256},
                     "sac": {"policy_hidden": [256, 256]}, **(extra or {})},
          "seeds": seeds}


def _write_run(path, lines, config=None, **config_kw):
  path.mkdir()
  (path / "config.json").write_text(json.dumps(config or _config(**config_kw)))
  (path / "metrics.jsonl").write_text("".join(json.dumps(x) + "\n" for x in lines))
  return path


# Two seeds; eval on every second log line; the normalized return is the eval
# return / 100 (an expert return of 100).
LINES = [
    {"chunk": 1, "env_steps": 400, "critic_loss": 1.0},
    {"chunk": 2, "env_steps": 800, "eval_return_per_seed": [10.0, 30.0],
     "eval_return_std_per_seed": [1.0, 2.0], "normalized_return_per_seed": [0.1, 0.3]},
    {"chunk": 3, "env_steps": 1200, "critic_loss": 0.5},
    {"chunk": 4, "env_steps": 1600, "eval_return_per_seed": [50.0, 70.0],
     "eval_return_std_per_seed": [1.0, 2.0], "normalized_return_per_seed": [0.5, 0.7]},
]


@pytest.fixture
def run(tmp_path):
  return _write_run(tmp_path / "run_a", LINES)


def test_read_curve_numbers(run):
  steps, returns = plot.read_curve(run)
  np.testing.assert_array_equal(steps, [800, 1600])
  np.testing.assert_array_equal(returns, [[10.0, 30.0], [50.0, 70.0]])
  steps, norm = plot.read_curve(run, normalized=True)
  np.testing.assert_array_equal(steps, [800, 1600])
  np.testing.assert_array_equal(norm, [[0.1, 0.3], [0.5, 0.7]])


def test_band_minmax_and_std():
  returns = np.array([[0.0, 10.0, 20.0], [50.0, 50.0, 80.0]])
  lo, hi = plot.seed_band(returns, "minmax")
  np.testing.assert_array_equal(lo, [0.0, 50.0])
  np.testing.assert_array_equal(hi, [20.0, 80.0])
  # Row 0: mean 10, population std sqrt((100 + 0 + 100) / 3) = 8.16497.
  # Row 1: mean 60, std sqrt((100 + 100 + 400) / 3) = 14.14214.
  lo, hi = plot.seed_band(returns, "std")
  np.testing.assert_allclose(lo, [10.0 - 8.164966, 60.0 - 14.142136], rtol=1e-6)
  np.testing.assert_allclose(hi, [10.0 + 8.164966, 60.0 + 14.142136], rtol=1e-6)


def test_run_label(tmp_path):
  a = _write_run(tmp_path / "a", LINES)
  assert plot.run_label(a) == "hopper/positional swil, 1 demo, 2 seeds"
  b = _write_run(tmp_path / "b", LINES, algo="sac", env="ant", backend="mjx", seeds=1)
  assert plot.run_label(b) == "ant/mjx sac, 1 seed"
  c = _write_run(tmp_path / "c", LINES, num_demos=10)
  assert plot.run_label(c) == "hopper/positional swil, 10 demos, 2 seeds"


def _with(changes: dict, **kw) -> dict:
  """_config(**kw) with dotted-key changes, e.g. {"reward.scale": 0.0}."""
  record = _config(**kw)
  for dotted, v in changes.items():
    *path, last = dotted.split(".")
    d = record["config"]
    for k in path:
      d = d.setdefault(k, {})
    d[last] = v
  return record


def test_labels_name_the_config_keys_that_differ(tmp_path):
  a = _write_run(tmp_path / "a", LINES, config=_with({"reward.scale": 0.0}))
  b = _write_run(tmp_path / "b", LINES)
  assert plot.differing_keys([a, b]) == ["reward.scale"]
  assert plot.run_labels([a, b]) == ["hopper/positional swil, 1 demo, 2 seeds, reward.scale=0",
                                     "hopper/positional swil, 1 demo, 2 seeds, reward.scale=1"]
  # Keys the label shows are not repeated; lists, strings, booleans, an absent key.
  c = _write_run(tmp_path / "c", LINES, config=_with(
      {"sac.policy_hidden": [64, 64], "reward.kind": "sw", "standardize": True}, num_demos=4))
  assert plot.differing_keys([b, c]) == ["num_demos", "reward.kind", "sac.policy_hidden",
                                         "standardize"]
  assert plot.run_labels([b, c]) == [
      "hopper/positional swil, 1 demo, 2 seeds, reward.kind=(absent), "
      "sac.policy_hidden=[256, 256], standardize=(absent)",
      "hopper/positional swil, 4 demos, 2 seeds, reward.kind=sw, sac.policy_hidden=[64, 64], "
      "standardize=true"]
  # Past MAX_LABEL_KEYS differing keys, the rest are counted.
  d = _write_run(tmp_path / "d", LINES, config=_with({f"k{i}": i for i in range(6)}))
  assert plot.run_labels([b, d])[1] == ("hopper/positional swil, 1 demo, 2 seeds, k0=0, k1=1, "
                                        "k2=2, k3=3, +2 more keys")
  # Nothing differs: the label as before, plus the run directory's name; one run: no diff.
  e = _write_run(tmp_path / "e", LINES)
  assert plot.run_labels([b, e]) == ["hopper/positional swil, 1 demo, 2 seeds [b]",
                                     "hopper/positional swil, 1 demo, 2 seeds [e]"]
  assert plot.run_labels([a]) == ["hopper/positional swil, 1 demo, 2 seeds"]


def test_cli_legend_shows_the_differing_key(tmp_path, monkeypatch):
  from matplotlib.axes import Axes
  seen, legend = [], Axes.legend

  def spy(self, *args, **kwargs):
    seen.append(self.get_legend_handles_labels()[1])
    return legend(self, *args, **kwargs)

  monkeypatch.setattr(Axes, "legend", spy)
  a = _write_run(tmp_path / "scale0", LINES, config=_with({"reward.scale": 0.0}))
  b = _write_run(tmp_path / "scale1", LINES)
  assert plot.main([str(a), str(b), "--out", str(tmp_path / "ab.png")]) == 0
  assert seen == [["hopper/positional swil, 1 demo, 2 seeds, reward.scale=0",
                   "hopper/positional swil, 1 demo, 2 seeds, reward.scale=1", "expert"]]
  seen.clear()   # --label, once per run directory, replaces them
  assert plot.main([str(a), str(b), "--out", str(tmp_path / "ab.png"),
                    "--label", "zeroed", "--label", "SWIL"]) == 0
  assert seen == [["zeroed", "SWIL", "expert"]]
  with pytest.raises(SystemExit) as e:
    plot.main([str(a), str(b), "--out", str(tmp_path / "ab.png"), "--label", "one"])
  assert e.value.code == 2


def test_plot_runs_writes_png_of_expected_size(run, tmp_path):
  out = plot.plot_runs([run], tmp_path / "fig" / "curve.png", title="t")
  assert out.is_file() and out.stat().st_size > 0
  img = np.asarray(Image.open(out).convert("RGB"))
  assert img.shape == (400, 640, 3)   # FIGSIZE (6.4, 4.0) in at 100 dpi
  assert img.std() > 0                # something was drawn


def test_two_runs_draw_more_than_one(run, tmp_path):
  other = [dict(x) for x in LINES]
  for x in other:
    if "eval_return_per_seed" in x:
      x["eval_return_per_seed"] = [v * 2 for v in x["eval_return_per_seed"]]
      x["normalized_return_per_seed"] = [v * 2 for v in x["normalized_return_per_seed"]]
  b = _write_run(tmp_path / "run_b", other)
  one = np.asarray(Image.open(plot.plot_runs([run], tmp_path / "one.png")).convert("RGB"))
  two = np.asarray(Image.open(plot.plot_runs([run, b], tmp_path / "two.png")).convert("RGB"))
  assert one.shape == two.shape and np.any(one != two)


def test_normalized_auto_and_forced(run, tmp_path):
  raw_only = [{k: v for k, v in x.items() if k != "normalized_return_per_seed"} for x in LINES]
  b = _write_run(tmp_path / "no_demos", raw_only, algo="sac")
  assert plot.has_normalized(run) and not plot.has_normalized(b)
  # Auto picks raw because one run lacks normalized returns; --normalized refuses.
  plot.plot_runs([run, b], tmp_path / "auto.png")
  with pytest.raises(plot.RunDirError, match="no_demos.*normalized_return_per_seed.*--raw"):
    plot.plot_runs([run, b], tmp_path / "forced.png", normalized=True)


def test_cut_last_line_is_dropped_with_warning(run):
  with open(run / "metrics.jsonl", "a") as f:
    f.write('{"chunk": 5, "env_steps": 2000, "eval_ret')
  with pytest.warns(UserWarning, match="last line 5 is cut"):
    steps, _ = plot.read_curve(run)
  np.testing.assert_array_equal(steps, [800, 1600])


def test_bad_run_dirs(tmp_path, run):
  with pytest.raises(plot.RunDirError, match="no such run directory"):
    plot.read_curve(tmp_path / "nope")
  (tmp_path / "empty").mkdir()
  with pytest.raises(plot.RunDirError, match="metrics.jsonl: missing"):
    plot.read_curve(tmp_path / "empty")
  no_eval = _write_run(tmp_path / "no_eval", [LINES[0]])
  with pytest.raises(plot.RunDirError, match="no eval interval"):
    plot.read_curve(no_eval)
  bad_mid = tmp_path / "bad_mid"
  bad_mid.mkdir()
  (bad_mid / "metrics.jsonl").write_text('{"env_steps": 1}\nnot json\n{"env_steps": 2}\n')
  with pytest.raises(plot.RunDirError, match="line 2 is not JSON"):
    plot.read_metrics(bad_mid)
  seeds = [dict(LINES[1]), dict(LINES[3], eval_return_per_seed=[1.0, 2.0, 3.0])]
  with pytest.raises(plot.RunDirError, match="line 2 has 3 seeds.*earlier lines have 2"):
    plot.read_curve(_write_run(tmp_path / "seeds", seeds))
  back = [LINES[3], LINES[1]]
  with pytest.raises(plot.RunDirError, match="do not increase"):
    plot.read_curve(_write_run(tmp_path / "back", back))
  (run / "config.json").unlink()
  with pytest.raises(plot.RunDirError, match="config.json: missing"):
    plot.plot_runs([run], tmp_path / "x.png")
  with pytest.raises(ValueError, match="end in .png"):
    plot.plot_runs([run], tmp_path / "x.jpg")
  with pytest.raises(ValueError, match="unknown band"):
    plot.plot_runs([run], tmp_path / "x.png", band="iqr")


def test_cli(run, tmp_path, capsys):
  out = tmp_path / "cli.png"
  assert plot.main([str(run), "--out", str(out), "--raw", "--band", "std"]) == 0
  assert capsys.readouterr().out.strip() == str(out)
  assert Image.open(out).size == (640, 400)
  assert plot.main([str(run)]) == 0   # default: RUN_DIR/eval_return.png
  assert (run / "eval_return.png").is_file()
  with pytest.raises(SystemExit) as e:
    plot.main([str(tmp_path / "missing")])
  assert e.value.code == 2

"""The controls of a run (`--controls`, train(reward_factors=...)): the per-arm split of
per-run figures, whatever the seed count."""
import pytest

from swil_jax import config


def _summary(factors, seeds):
  """A summary.json-like record of len(factors) arms x `seeds` seeds (runlog.RunDir.finish)."""
  runs = len(factors) * seeds
  return {"env_steps": 300, "eval_return_mean_per_seed": [float(r) for r in range(runs)],
          "eval_return_std_per_seed": [0.5] * runs, "normalized_return_per_seed": None,
          "expert_return": 10.0, "seeds": seeds, "reward_factors": list(factors),
          "env_reward_factors": [0.0] * len(factors), "device": "cpu"}


@pytest.mark.parametrize("seeds", [1, 2, 3])
def test_split_arms_has_one_schema_for_every_seed_count(seeds):
  """Each arm holds exactly the "*_per_seed" lists, its `seeds` values in run order; the
  factor lists stay whole even where their length equals the run count (one seed)."""
  factors = (1.0, 0.0, -1.0)
  arms = config.split_arms(_summary(factors, seeds), factors, None, seeds)
  assert list(arms) == ["swil", "zero", "flipped"]
  for a, name in enumerate(arms):
    assert set(arms[name]) == {"eval_return_mean_per_seed", "eval_return_std_per_seed"}
    assert arms[name]["eval_return_mean_per_seed"] == [float(a * seeds + j)
                                                       for j in range(seeds)]


def test_split_arms_refuses_a_per_seed_list_of_another_length():
  with pytest.raises(ValueError, match="eval_return_mean_per_seed \\(5\\) should hold one value "
                                       "per run \\(3 arms x 2 seeds = 6\\)"):
    config.split_arms({"eval_return_mean_per_seed": [0.0] * 5}, (1.0, 0.0, -1.0), None, 2)


# ----------------------------------------------------------------------------- progress bar

def test_progress_bar_shows_each_arms_eval_return(capsys):
  """With arms the bar shows SWIL's eval return and each control's (train.eval_shown: the
  mean over each arm's seeds), not their mean; without arms the mean over the seeds."""
  from swil_jax import runlog, train
  factors, env_factors = (1.0, 0.0, -1.0, 0.0), (0.0, 0.0, 0.0, 1.0)
  line = {"eval_return_mean": 20.8,
          "eval_return_per_seed": [45.0, 46.6, 1.0, 2.0, -3.0, -4.0, 30.0, 31.0]}
  shown = train.eval_shown(line, factors, env_factors, 2)
  assert shown == {"swil": 45.8, "zero": 1.5, "flipped": -3.5, "sac": 30.5}
  assert train.eval_shown(line, None, None, 8) == 20.8
  bar = runlog.Progress(1000, enabled=True)
  bar.update(500, 1234.0, shown)
  err = capsys.readouterr().err
  assert "| eval return swil 45.8, zero 1.5, flipped -3.5, sac 30.5 |" in err
  assert "20.8" not in err
  bar.update(500, 1234.0, 20.8)
  assert "| eval return 20.8 |" in capsys.readouterr().err
  bar.update(0, 0.0, None)
  assert "| eval return - |" in capsys.readouterr().err


# The --cpu-devices record of a run and the refused resumes on another count:
# tests/test_cpu_devices.py (which shares its `--cpu-devices 2` run).

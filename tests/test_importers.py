"""Tests for swil_jax.importers: small files in each layout, exact arrays."""
import subprocess
import sys

import h5py
import numpy as np
import pytest

from swil_jax import demos
from swil_jax import importers


def obs_rows(start, count, o=2):
  """Rows [start + k, 10 * (start + k)] so every state is recognisable."""
  k = np.arange(start, start + count, dtype=np.float64)
  return np.stack([k, 10 * k], axis=1)[:, :o]


# ---------------------------------------------------------------------------
# Minari.


def write_minari(path, episodes):
  """episodes: {minari_id: (obs [T+1,O], act [T,A], rew, term, trunc)}."""
  path.parent.mkdir(parents=True, exist_ok=True)
  with h5py.File(path, "w") as f:
    f.attrs["dataset_id"] = "mujoco/hopper/expert-v0"
    for eid, (obs, act, rew, term, trunc) in episodes.items():
      g = f.create_group(f"episode_{eid}")
      g.attrs["id"] = eid
      g.create_dataset("observations", data=obs)
      g.create_dataset("actions", data=act)
      g.create_dataset("rewards", data=rew)
      g.create_dataset("terminations", data=term)
      g.create_dataset("truncations", data=trunc)
      g.create_dataset("infos", data=np.array(["{}"] * len(act), dtype="S2"))


def minari_episodes():
  # Minari ids 0, 2, 10: numeric order 0, 2, 10 (lexicographic would be
  # 0, 10, 2). T = 3 (terminated), 2 (truncated), 1 (truncated).
  return {
      0: (obs_rows(0, 4), np.array([[.1], [.2], [.3]], np.float32),
          np.array([1., 2., 3.]), np.array([0, 0, 1], bool), np.zeros(3, bool)),
      10: (obs_rows(20, 2), np.array([[.7]], np.float32), np.array([7.]),
           np.zeros(1, bool), np.ones(1, bool)),
      2: (obs_rows(10, 3), np.array([[.4], [.5]], np.float32),
          np.array([4., 5.]), np.zeros(2, bool), np.array([0, 1], bool)),
  }


def test_minari_exact(tmp_path):
  src = tmp_path / "hopper-expert-v0"
  write_minari(src / "data" / "main_data.hdf5", minari_episodes())
  out = importers.convert("minari", src, tmp_path / "out", env="hopper",
                          obs_size=2, action_size=1)
  d = demos.load_demos(out, env_name="hopper")
  # Episode 0: states 0..3; episode 2: states 10..12; episode 10: 20..21.
  np.testing.assert_array_equal(d.observations[:, 0], [0, 1, 2, 10, 11, 20])
  np.testing.assert_array_equal(d.next_observations[:, 0],
                                [1, 2, 3, 11, 12, 21])
  np.testing.assert_array_equal(d.observations[:, 1], [0, 10, 20, 100, 110, 200])
  np.testing.assert_array_equal(d.actions[:, 0],
                                np.float32([.1, .2, .3, .4, .5, .7]))
  np.testing.assert_array_equal(d.rewards, [1, 2, 3, 4, 5, 7])
  np.testing.assert_array_equal(d.terminations, [0, 0, 1, 0, 0, 0])
  np.testing.assert_array_equal(d.truncations, [0, 0, 0, 0, 1, 1])
  np.testing.assert_array_equal(d.episode_ids, [0, 0, 0, 1, 1, 2])
  m = d.metadata
  assert m["episode_returns"] == [6.0, 9.0, 7.0]
  assert m["backend"] == "external"
  assert m["source"]["minari_episode_ids"] == [0, 2, 10]
  assert m["source"]["dataset_id"] == "mujoco/hopper/expert-v0"
  assert m["produced_by"].startswith("python -m swil_jax.importers minari ")


def test_minari_accepts_file_path_and_skips_empty(tmp_path):
  eps = minari_episodes()
  eps[3] = (obs_rows(30, 1), np.zeros((0, 1), np.float32), np.zeros(0),
            np.zeros(0, bool), np.zeros(0, bool))
  write_minari(tmp_path / "main_data.hdf5", eps)
  c = importers.read_minari(tmp_path / "main_data.hdf5")
  assert c.source["skipped_empty_episodes"] == [3]
  np.testing.assert_array_equal(c.episode_ids, [0, 0, 0, 1, 1, 2])


@pytest.mark.parametrize("breakage,field,problem", [
    ("obs_T", "episode_2/observations", "T + 1 = 3"),
    ("flag_mid", "episode_0/terminations", "step 0 of 3"),
    ("int_actions", "episode_0/actions", "floating point"),
    ("no_rewards", "episode_10/rewards", "missing"),
    ("dict_obs", "episode_0/observations", "is a group"),
    ("nan", "episode_2/actions", "NaN"),
])
def test_minari_errors(tmp_path, breakage, field, problem):
  eps = minari_episodes()
  path = tmp_path / "main_data.hdf5"
  if breakage == "obs_T":
    eps[2] = (eps[2][0][:-1],) + eps[2][1:]
  elif breakage == "flag_mid":
    eps[0] = eps[0][:3] + (np.array([1, 0, 1], bool), eps[0][4])
  elif breakage == "int_actions":
    eps[0] = (eps[0][0], np.array([[0], [1], [2]])) + eps[0][2:]
  elif breakage == "nan":
    eps[2] = (eps[2][0], np.array([[np.nan], [.5]], np.float32)) + eps[2][2:]
  write_minari(path, eps)
  with h5py.File(path, "a") as f:
    if breakage == "no_rewards":
      del f["episode_10/rewards"]
    elif breakage == "dict_obs":
      del f["episode_0/observations"]
      f.create_group("episode_0/observations").create_dataset(
          "pos", data=obs_rows(0, 4))
  with pytest.raises(demos.DemoError) as info:
    importers.read_minari(path)
  msg = str(info.value)
  assert str(path) in msg and f"'{field}'" in msg and problem in msg, msg


def test_minari_missing_and_not_hdf5(tmp_path):
  with pytest.raises(demos.DemoError, match="no Minari main_data.hdf5"):
    importers.read_minari(tmp_path)
  (tmp_path / "main_data.hdf5").write_bytes(b"not hdf5")
  with pytest.raises(demos.DemoError, match="not a readable HDF5 file"):
    importers.read_minari(tmp_path)


def test_h5py_missing_is_a_clear_import_error(tmp_path, monkeypatch):
  monkeypatch.setitem(sys.modules, "h5py", None)  # makes `import h5py` fail
  with pytest.raises(ImportError, match="needs h5py.*pip install h5py"):
    importers.read_d4rl(tmp_path / "x.hdf5")


# ---------------------------------------------------------------------------
# D4RL.


def write_d4rl(path, *, next_obs=True):
  # N = 7 rows; terminal at row 2, timeout at row 4, rows 5-6 trail off.
  with h5py.File(path, "w") as f:
    f.create_dataset("observations", data=obs_rows(0, 7).astype(np.float32))
    if next_obs:
      # Distinct from obs[t + 1] so the test sees which one is used.
      f.create_dataset("next_observations",
                       data=(obs_rows(0, 7) + 0.5).astype(np.float32))
    f.create_dataset("actions", data=np.arange(7, dtype=np.float32)[:, None])
    f.create_dataset("rewards", data=np.arange(7, dtype=np.float32) + 1)
    f.create_dataset("terminals", data=np.array([0, 0, 1, 0, 0, 0, 0], bool))
    f.create_dataset("timeouts", data=np.array([0, 0, 0, 0, 1, 0, 0], bool))
    f.create_dataset("infos/qpos", data=np.zeros((7, 3)))
    f.create_dataset("metadata/algorithm", data="SAC")


def test_d4rl_with_next_observations(tmp_path):
  write_d4rl(tmp_path / "d.hdf5")
  out = importers.convert("d4rl", tmp_path / "d.hdf5", tmp_path / "out",
                          env="hopper")
  d = demos.load_demos(out)
  np.testing.assert_array_equal(d.observations[:, 0], [0, 1, 2, 3, 4, 5, 6])
  np.testing.assert_array_equal(d.next_observations[:, 0],
                                [.5, 1.5, 2.5, 3.5, 4.5, 5.5, 6.5])
  np.testing.assert_array_equal(d.episode_ids, [0, 0, 0, 1, 1, 2, 2])
  np.testing.assert_array_equal(d.terminations, [0, 0, 1, 0, 0, 0, 0])
  # Row 4 is a timeout; row 6 is cut by the end of the data.
  np.testing.assert_array_equal(d.truncations, [0, 0, 0, 0, 1, 0, 1])
  # Returns: 1+2+3 = 6, 4+5 = 9, 6+7 = 13.
  assert d.metadata["episode_returns"] == [6.0, 9.0, 13.0]
  assert d.metadata["source"]["dropped_final_transitions"] == 0


def test_d4rl_without_next_observations_drops_episode_ends(tmp_path):
  write_d4rl(tmp_path / "d.hdf5", next_obs=False)
  c = importers.read_d4rl(tmp_path / "d.hdf5")
  t = c.transitions
  # Episodes rows 0-2, 3-4, 5-6 each lose their last row (successor unknown):
  # kept rows 0, 1 | 3 | 5 with s' = obs[t + 1] = 1, 2 | 4 | 6.
  np.testing.assert_array_equal(t["observations"][:, 0], [0, 1, 3, 5])
  np.testing.assert_array_equal(t["next_observations"][:, 0], [1, 2, 4, 6])
  np.testing.assert_array_equal(t["rewards"], [1, 2, 4, 6])
  np.testing.assert_array_equal(t["actions"][:, 0], [0, 1, 3, 5])
  np.testing.assert_array_equal(c.episode_ids, [0, 0, 1, 2])
  np.testing.assert_array_equal(t["terminations"], [0, 0, 0, 0])
  np.testing.assert_array_equal(t["truncations"], [0, 1, 1, 1])
  assert c.source["dropped_final_transitions"] == 3


@pytest.mark.parametrize("breakage,field,problem", [
    ("short_rewards", "rewards", "has 6 rows"),
    ("no_timeouts", "timeouts", "missing"),
    ("flags_2", "terminals", "0/1"),
    ("next_O", "next_observations", "O=1"),
])
def test_d4rl_errors(tmp_path, breakage, field, problem):
  path = tmp_path / "d.hdf5"
  write_d4rl(path)
  with h5py.File(path, "a") as f:
    if breakage == "short_rewards":
      del f["rewards"]
      f.create_dataset("rewards", data=np.zeros(6, np.float32))
    elif breakage == "no_timeouts":
      del f["timeouts"]
    elif breakage == "flags_2":
      del f["terminals"]
      f.create_dataset("terminals", data=np.full(7, 2.0, np.float32))
    else:
      del f["next_observations"]
      f.create_dataset("next_observations", data=np.zeros((7, 1), np.float32))
  with pytest.raises(demos.DemoError) as info:
    importers.read_d4rl(path)
  msg = str(info.value)
  assert str(path) in msg and f"'{field}'" in msg and problem in msg, msg


# ---------------------------------------------------------------------------
# imitation (old .npz layout of imitation.data.types.save).


def write_imitation(path, trajs, *, rews=True):
  """trajs: list of (obs [T+1,O], acts [T,A], rews [T], terminal), saved the
  way imitation's types.save did (infos as a pickled object array)."""
  condensed = {
      "obs": np.concatenate([t[0] for t in trajs]),
      "acts": np.concatenate([t[1] for t in trajs]),
      "infos": np.concatenate([np.full(len(t[1]), {}) for t in trajs]),
      "terminal": np.array([t[3] for t in trajs]),
      "indices": np.cumsum([len(t[1]) for t in trajs[:-1]]),
  }
  if rews:
    condensed["rews"] = np.concatenate([t[2] for t in trajs])
  with open(path, "wb") as f:
    np.savez_compressed(f, **condensed)


def imitation_trajs():
  return [
      (obs_rows(0, 4), np.array([[.1], [.2], [.3]]), np.array([1., 1., 1.]),
       True),
      (obs_rows(10, 3), np.array([[.4], [.5]]), np.array([2., 2.]), False),
      (obs_rows(20, 5), np.array([[.6], [.7], [.8], [.9]]),
       np.array([3., 3., 3., 3.]), True),
  ]


def test_imitation_npz_exact(tmp_path):
  write_imitation(tmp_path / "t.npz", imitation_trajs())
  out = importers.convert("imitation", tmp_path / "t.npz", tmp_path / "out",
                          env="hopper", time_limit=4)
  d = demos.load_demos(out)
  np.testing.assert_array_equal(d.observations[:, 0],
                                [0, 1, 2, 10, 11, 20, 21, 22, 23])
  np.testing.assert_array_equal(d.next_observations[:, 0],
                                [1, 2, 3, 11, 12, 21, 22, 23, 24])
  np.testing.assert_array_equal(d.actions[:, 0], np.float32(
      [.1, .2, .3, .4, .5, .6, .7, .8, .9]))
  np.testing.assert_array_equal(d.episode_ids, [0, 0, 0, 1, 1, 2, 2, 2, 2])
  # Traj 0: terminal, 3 steps != time limit 4 -> termination. Traj 1: not
  # terminal -> truncation. Traj 2: terminal with exactly 4 steps -> truncation.
  np.testing.assert_array_equal(d.terminations, [0, 0, 1, 0, 0, 0, 0, 0, 0])
  np.testing.assert_array_equal(d.truncations, [0, 0, 0, 0, 1, 0, 0, 0, 1])
  assert d.metadata["episode_returns"] == [3.0, 4.0, 12.0]
  assert "--time-limit 4" in d.metadata["produced_by"]


def test_imitation_default_rule_and_single_trajectory(tmp_path):
  # One trajectory: indices = np.cumsum([]) is an empty float64 array.
  write_imitation(tmp_path / "t.npz", imitation_trajs()[2:])
  c = importers.read_imitation(tmp_path / "t.npz")
  np.testing.assert_array_equal(c.transitions["terminations"], [0, 0, 0, 1])
  np.testing.assert_array_equal(c.transitions["truncations"], [0, 0, 0, 0])
  np.testing.assert_array_equal(c.episode_ids, [0, 0, 0, 0])


def test_imitation_errors(tmp_path):
  path = tmp_path / "t.npz"
  write_imitation(path, imitation_trajs(), rews=False)
  with pytest.raises(demos.DemoError, match="field 'rews': missing"):
    importers.read_imitation(path)
  trajs = imitation_trajs()
  trajs[1] = (trajs[1][0][:-1],) + trajs[1][1:]  # T obs instead of T + 1
  write_imitation(path, trajs)
  with pytest.raises(demos.DemoError, match="field 'obs'.*len\\(acts\\) \\+ E"):
    importers.read_imitation(path)
  import pickle
  path.write_bytes(pickle.dumps([1, 2, 3]))
  with pytest.raises(demos.DemoError, match="old pickle layout.*refused"):
    importers.read_imitation(path)
  path.write_text("obs,acts,rews\n0.1,0.2,1.0\n")   # a CSV renamed .npz: not "pickle"
  with pytest.raises(demos.DemoError, match=f"^{path} is not a NumPy .npz archive; it looks "
                                            "like a CSV or other text file, starting 'obs,acts"):
    importers.read_imitation(path)
  with pytest.raises(demos.DemoError, match="missing"):
    importers.read_imitation(tmp_path / "none.npz")


def test_imitation_hf_directory_needs_datasets(tmp_path, monkeypatch):
  monkeypatch.setitem(sys.modules, "datasets", None)  # `import datasets` fails
  with pytest.raises(ImportError, match="HuggingFace datasets layout"):
    importers.read_imitation(tmp_path)


# ---------------------------------------------------------------------------
# CLI.


def test_cli_main_and_errors(tmp_path, capsys):
  write_d4rl(tmp_path / "d.hdf5")
  out = tmp_path / "data" / "hopper"
  argv = ["d4rl", str(tmp_path / "d.hdf5"), str(out), "--env", "hopper",
          "--obs-size", "2", "--action-size", "1"]
  assert importers.main(argv) == 0
  assert "3 episodes, 7 transitions" in capsys.readouterr().out
  d = demos.load_demos(out, env_name="hopper", obs_size=2, action_size=1)
  assert d.metadata["produced_by"] == (
      "python -m swil_jax.importers d4rl " + str(tmp_path / "d.hdf5") + " "
      + str(out) + " --env hopper --obs-size 2 --action-size 1")
  assert importers.main(argv) == 1  # exists, no --overwrite
  assert "overwrite" in capsys.readouterr().err
  assert importers.main(argv[:-4] + ["--obs-size", "11"]) == 1
  assert "size 2 does not match the env's 11" in capsys.readouterr().err


def test_cli_module_runs(tmp_path):
  write_imitation(tmp_path / "t.npz", imitation_trajs())
  out = tmp_path / "out"
  r = subprocess.run(
      [sys.executable, "-m", "swil_jax.importers", "imitation",
       str(tmp_path / "t.npz"), str(out), "--env", "hopper"],
      capture_output=True, text=True, timeout=120,
      env={"JAX_PLATFORMS": "cpu", "PATH": "/usr/bin:/bin"})
  assert r.returncode == 0, r.stderr
  assert "3 episodes, 9 transitions, return 6.33" in r.stdout
  assert demos.load_demos(out).num_episodes == 3

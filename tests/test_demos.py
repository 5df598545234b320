"""Tests for swil_jax.demos: save/load round trip, every loader error, select,
sample_expert, and a property-based fuzz of the loader."""
import io
import json
import os
import pickle
import zipfile

import hypothesis
from hypothesis import strategies as st
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from swil_jax import demos
from swil_jax import types

# Three episodes of lengths 5, 3, 7 (N = 15), O = 2, A = 1. Row i has
# observations[i] = [i, 100 + i] so selected rows can be read off the values.
LENGTHS = (5, 3, 7)
N = sum(LENGTHS)
META = {"env": "hopper", "backend": "mjx", "produced_by": "pytest"}


def make_arrays():
  i = np.arange(N, dtype=np.float32)
  ids = np.repeat(np.arange(3), LENGTHS).astype(np.int32)
  term = np.zeros(N, np.float32)
  term[4] = 1.0            # episode 0 falls over at its last step
  trunc = np.zeros(N, np.float32)
  trunc[14] = 1.0          # episode 2 hits the time limit
  return {
      "observations": np.stack([i, 100 + i], axis=1),
      "actions": (i / 10)[:, None],
      "next_observations": np.stack([i + 1, 101 + i], axis=1),
      "rewards": np.full(N, 0.5, np.float32) + (ids == 1),  # 0.5 or 1.5
      "terminations": term,
      "truncations": trunc,
      "episode_ids": ids,
  }


@pytest.fixture
def saved(tmp_path):
  arrays = make_arrays()
  ids = arrays.pop("episode_ids")
  directory = tmp_path / "hopper"
  demos.save_demos(directory, arrays, ids, META)
  return directory


def read_meta(directory):
  return json.loads((directory / demos.METADATA_FILE).read_text())


def write_meta(directory, meta):
  (directory / demos.METADATA_FILE).write_text(json.dumps(meta))


def write_npz(directory, arrays):
  with open(directory / demos.DEMOS_FILE, "wb") as f:
    np.savez(f, **arrays)


def assert_error(fn, file, field, *more):
  with pytest.raises(demos.DemoError) as info:
    fn()
  msg = str(info.value)
  assert str(file) in msg, msg
  if field is not None:
    assert f"'{field}'" in msg, msg
  for text in more:
    assert text in msg, msg
  return msg


# ---------------------------------------------------------------------------
# Round trip.


def test_round_trip_values_and_metadata(saved):
  d = demos.load_demos(saved, env_name="hopper", obs_size=2, action_size=1)
  want = make_arrays()
  for field in demos.FIELDS:
    np.testing.assert_array_equal(getattr(d, field), want[field])
    assert getattr(d, field).dtype == (np.int32 if field == "episode_ids"
                                       else np.float32)
  m = d.metadata
  # Returns: 5 * 0.5 = 2.5, 3 * 1.5 = 4.5, 7 * 0.5 = 3.5; mean 3.5,
  # population std sqrt((1 + 1 + 0) / 3) = 0.8165.
  assert m["episode_returns"] == [2.5, 4.5, 3.5]
  assert m["episode_lengths"] == [5, 3, 7]
  assert m["return_mean"] == 3.5
  assert m["return_std"] == pytest.approx(np.sqrt(2 / 3), abs=1e-12)
  assert (m["obs_size"], m["action_size"], m["num_episodes"]) == (2, 1, 3)
  assert m["format_version"] == 1 and m["policy_checksum"] is None
  assert m["env"] == "hopper" and m["produced_by"] == "pytest"
  assert d.num_episodes == 3
  np.testing.assert_array_equal(d.episode_lengths, LENGTHS)
  # No temporary files left behind.
  assert sorted(os.listdir(saved)) == [demos.DEMOS_FILE, demos.METADATA_FILE]


def test_save_accepts_transition_and_bool_flags(tmp_path):
  a = make_arrays()
  t = types.Transition(
      observation=a["observations"].astype(np.float64),
      action=jnp.asarray(a["actions"]),
      reward=a["rewards"],
      next_observation=a["next_observations"],
      termination=a["terminations"].astype(bool),
      truncation=a["truncations"].astype(bool))
  demos.save_demos(tmp_path, t, a["episode_ids"].astype(np.int64),
                   {**META, "policy_checksum": "abc", "seed": 3})
  d = demos.load_demos(tmp_path)
  np.testing.assert_array_equal(d.terminations, a["terminations"])
  assert d.terminations.dtype == np.float32 and d.episode_ids.dtype == np.int32
  assert d.metadata["policy_checksum"] == "abc" and d.metadata["seed"] == 3


def test_save_refuses_overwrite_unless_asked(saved):
  a = make_arrays()
  ids = a.pop("episode_ids")
  with pytest.raises(demos.DemoError, match="exists.*overwrite=True"):
    demos.save_demos(saved, a, ids, META)
  a["rewards"] = a["rewards"] * 2
  demos.save_demos(saved, a, ids, META, overwrite=True)
  assert demos.load_demos(saved).metadata["episode_returns"] == [5.0, 9.0, 7.0]


def test_save_rejects_bad_input(tmp_path):
  a = make_arrays()
  ids = a.pop("episode_ids")
  with pytest.raises(demos.DemoError, match="'produced_by': missing"):
    demos.save_demos(tmp_path, a, ids, {"env": "hopper", "backend": "mjx"})
  with pytest.raises(demos.DemoError, match="'obs_size' is 3"):
    demos.save_demos(tmp_path, a, ids, {**META, "obs_size": 3})
  with pytest.raises(demos.DemoError, match="transitions: field 'rewards'"):
    demos.save_demos(tmp_path, {**a, "rewards": a["rewards"][:-1]}, ids, META)
  with pytest.raises(demos.DemoError, match="missing field.*actions"):
    demos.save_demos(tmp_path, {k: v for k, v in a.items() if k != "actions"},
                     ids, META)
  with pytest.raises(demos.DemoError, match="JSON"):
    demos.save_demos(tmp_path, a, ids, {**META, "x": np.float32(1)})
  assert not os.listdir(tmp_path)  # nothing written on failure


# ---------------------------------------------------------------------------
# Every loader error names the file and the field.


def test_missing_directory(tmp_path):
  assert_error(lambda: demos.load_demos(tmp_path / "nope"), tmp_path / "nope",
               None, "does not exist")


@pytest.mark.parametrize("name", [demos.DEMOS_FILE, demos.METADATA_FILE])
def test_missing_file(saved, name):
  (saved / name).unlink()
  assert_error(lambda: demos.load_demos(saved), saved / name, None, "missing")


@pytest.mark.parametrize("content", [b"", b"not a zip file at all",
                                     b"\x93NUMPY garbage"])
def test_corrupt_npz(saved, content):
  (saved / demos.DEMOS_FILE).write_bytes(content)
  assert_error(lambda: demos.load_demos(saved), saved / demos.DEMOS_FILE, None)


@pytest.mark.parametrize("content, found", [
    (b"obs_0,obs_1,action_0\n0.1,0.2,0.3\n",
     "it looks like a CSV or other text file, starting 'obs_0,obs_1,action_0'"),
    (b'{"observations": [[0.1]]}', "it looks like JSON, starting "),
    (pickle.dumps({"observations": [0.1]}), "it looks like a Python pickle"),
    (b"", "it is empty (0 bytes)"),
    (bytes(range(200, 256)), "it starts with the bytes b'\\xc8\\xc9"),
])
def test_a_file_that_is_not_an_npz_is_named_so(saved, content, found):
  """Not numpy's hint to load it with allow_pickle (a CSV renamed demos.npz got that)."""
  path = saved / demos.DEMOS_FILE
  path.write_bytes(content)
  msg = assert_error(lambda: demos.load_demos(saved), path, None,
                     f"{path} is not a NumPy .npz archive; ", found)
  assert "allow_pickle" not in msg and "pickle.load" not in msg


def test_truncated_npz(saved):
  path = saved / demos.DEMOS_FILE
  path.write_bytes(path.read_bytes()[:-30])
  assert_error(lambda: demos.load_demos(saved), path, None, "corrupt")


def test_corrupt_member_names_field(saved):
  # Flip a byte inside the compressed data of 'rewards': CRC/zlib failure.
  path = saved / demos.DEMOS_FILE
  raw = bytearray(path.read_bytes())
  info = zipfile.ZipFile(io.BytesIO(bytes(raw))).getinfo("rewards.npy")
  start = info.header_offset + 30 + len(info.filename) + len(info.extra)
  raw[start + info.compress_size // 2] ^= 0xFF
  path.write_bytes(bytes(raw))
  assert_error(lambda: demos.load_demos(saved), path, "rewards")


@pytest.mark.parametrize("content", ['{"env": "hopper"', "[1, 2]", "\xff\xfe",
                                     '{"return_mean": NaN}'])
def test_corrupt_json(saved, content):
  path = saved / demos.METADATA_FILE
  path.write_bytes(content.encode("latin-1"))
  assert_error(lambda: demos.load_demos(saved), path, None)


@pytest.mark.parametrize("field", demos.FIELDS)
def test_missing_array(saved, field):
  a = make_arrays()
  del a[field]
  write_npz(saved, a)
  assert_error(lambda: demos.load_demos(saved), saved / demos.DEMOS_FILE,
               field, "missing")


def test_unexpected_array(saved):
  write_npz(saved, {**make_arrays(), "infos": np.zeros(N)})
  assert_error(lambda: demos.load_demos(saved), saved / demos.DEMOS_FILE,
               "infos", "unexpected")


def test_pickled_object_array(saved):
  a = make_arrays()
  a["rewards"] = np.array([{}] * N, dtype=object)
  write_npz(saved, a)
  assert_error(lambda: demos.load_demos(saved), saved / demos.DEMOS_FILE,
               "rewards")


@pytest.mark.parametrize("field,dtype", [
    ("observations", np.int32), ("observations", np.float64),
    ("actions", np.float16), ("next_observations", np.int64),
    ("rewards", np.float64), ("terminations", np.int32),
    ("episode_ids", np.float32)])
def test_wrong_dtype(saved, field, dtype):
  a = make_arrays()
  a[field] = a[field].astype(dtype)
  write_npz(saved, a)
  assert_error(lambda: demos.load_demos(saved), saved / demos.DEMOS_FILE,
               field, "dtype")


def test_big_endian_float_rejected(saved):
  a = make_arrays()
  a["observations"] = a["observations"].astype(">f4")
  write_npz(saved, a)
  assert_error(lambda: demos.load_demos(saved), saved / demos.DEMOS_FILE,
               "observations", "float32")


@pytest.mark.parametrize("field,shape", [
    ("observations", (N * 2,)), ("actions", (N,)), ("rewards", (N, 1)),
    ("episode_ids", (N, 1))])
def test_wrong_ndim(saved, field, shape):
  a = make_arrays()
  a[field] = a[field].reshape(shape)
  write_npz(saved, a)
  assert_error(lambda: demos.load_demos(saved), saved / demos.DEMOS_FILE,
               field, "dimensions")


@pytest.mark.parametrize("field", demos.FIELDS[1:])
def test_mismatched_rows(saved, field):
  a = make_arrays()
  a[field] = a[field][:-1]
  write_npz(saved, a)
  assert_error(lambda: demos.load_demos(saved), saved / demos.DEMOS_FILE,
               field, f"has {N - 1} rows", f"'observations' has {N}")


def test_next_obs_size_mismatch(saved):
  a = make_arrays()
  a["next_observations"] = a["next_observations"][:, :1]
  write_npz(saved, a)
  assert_error(lambda: demos.load_demos(saved), saved / demos.DEMOS_FILE,
               "next_observations", "O=1", "O=2")


def test_zero_episodes(saved):
  a = {k: v[:0] for k, v in make_arrays().items()}
  write_npz(saved, a)
  assert_error(lambda: demos.load_demos(saved), saved / demos.DEMOS_FILE,
               "episode_ids", "zero episodes")


@pytest.mark.parametrize("field,row,value", [
    ("observations", 3, np.nan), ("next_observations", 14, np.inf),
    ("actions", 0, -np.inf), ("rewards", 7, np.nan),
    ("terminations", 2, np.nan)])
def test_non_finite(saved, field, row, value):
  a = make_arrays()
  a[field][row] = value
  write_npz(saved, a)
  assert_error(lambda: demos.load_demos(saved), saved / demos.DEMOS_FILE,
               field, "NaN/inf", f"row {row}")


def test_flags_not_binary(saved):
  a = make_arrays()
  a["truncations"][14] = 0.5
  write_npz(saved, a)
  assert_error(lambda: demos.load_demos(saved), saved / demos.DEMOS_FILE,
               "truncations", "0 or 1")


@pytest.mark.parametrize("field", ["terminations", "truncations"])
def test_flag_inside_episode(saved, field):
  a = make_arrays()
  a[field][6] = 1.0  # row 6 is in the middle of episode 1 (rows 5..7)
  write_npz(saved, a)
  assert_error(lambda: demos.load_demos(saved), saved / demos.DEMOS_FILE,
               field, "row 6", "episode 1 continues")


@pytest.mark.parametrize("ids,problem", [
    ([1] * 5 + [2] * 3 + [3] * 7, "start at 0"),
    ([0] * 5 + [2] * 3 + [3] * 7, "row 5 jumps from 0 to 2"),
    ([0] * 5 + [1] * 3 + [0] * 7, "row 8 jumps from 1 to 0"),
])
def test_non_contiguous_episode_ids(saved, ids, problem):
  a = make_arrays()
  a["episode_ids"] = np.array(ids, np.int32)
  write_npz(saved, a)
  assert_error(lambda: demos.load_demos(saved), saved / demos.DEMOS_FILE,
               "episode_ids", problem)


@pytest.mark.parametrize("key", ["env", "backend", "produced_by", "created",
                                 "obs_size", "episode_returns", "return_std",
                                 "format_version"])
def test_missing_metadata_key(saved, key):
  meta = read_meta(saved)
  del meta[key]
  write_meta(saved, meta)
  assert_error(lambda: demos.load_demos(saved), saved / demos.METADATA_FILE,
               key, "missing")


@pytest.mark.parametrize("key,value,problem", [
    ("obs_size", 3, "is 3 but demos.npz has 2"),
    ("action_size", "1", "is '1'"),
    ("num_episodes", 2, "is 2"),
    ("episode_lengths", [5, 4, 6], "episode 1 has length 4"),
    ("episode_lengths", [5, 3], "list of 3"),
    ("episode_returns", [2.5, 4.6, 3.5], "episode 1 return 4.6"),
    ("episode_returns", [2.5, "x", 3.5], "entry 1"),
    ("return_mean", 3.6, "is 3.6"),
    ("return_std", None, "is None"),
    ("format_version", 2, "version 1"),
    ("created", "yesterday", "ISO 8601"),
    ("env", "", "non-empty string"),
    ("policy_checksum", 5, "non-empty string"),
])
def test_metadata_disagrees(saved, key, value, problem):
  meta = read_meta(saved)
  meta[key] = value
  write_meta(saved, meta)
  assert_error(lambda: demos.load_demos(saved), saved / demos.METADATA_FILE,
               key, problem)


def test_metadata_returns_within_tolerance_load(saved):
  meta = read_meta(saved)
  meta["episode_returns"] = [2.5 + 5e-4, 4.5, 3.5]  # atol 1e-3
  write_meta(saved, meta)
  assert demos.load_demos(saved).metadata["episode_returns"][0] == 2.5005


def test_env_name_mismatch(saved):
  assert_error(lambda: demos.load_demos(saved, env_name="walker2d"),
               saved / demos.METADATA_FILE, "env", "'hopper'", "'walker2d'")


def test_env_obs_size_mismatch(saved):
  assert_error(lambda: demos.load_demos(saved, obs_size=11),
               saved / demos.DEMOS_FILE, "observations", "O=2", "11")


def test_env_action_size_mismatch(saved):
  assert_error(lambda: demos.load_demos(saved, action_size=3),
               saved / demos.DEMOS_FILE, "actions", "A=1", "3")


# ---------------------------------------------------------------------------
# select.


def test_select_subsample_hand_checked(saved):
  d = demos.load_demos(saved)
  # ς = 3, lengths 5, 3, 7 -> counts max(1, T // 3) = 1, 1, 2; offsets drawn
  # from [0, 3) each; default_rng(SeedSequence(3)) draws 2, 0, 0. Episode
  # starts 0, 5, 8 -> rows 0+2 = 2; 5+0 = 5; 8+0 = 8 and 8+3 = 11.
  t = demos.select(d, 3, 3, 3)
  np.testing.assert_array_equal(t.observation[:, 0], [2, 5, 8, 11])
  np.testing.assert_array_equal(t.next_observation[:, 0], [3, 6, 9, 12])
  np.testing.assert_array_equal(t.action[:, 0], np.float32([0.2, 0.5, 0.8, 1.1]))
  np.testing.assert_array_equal(t.reward, [0.5, 1.5, 0.5, 0.5])
  np.testing.assert_array_equal(t.termination, [0, 0, 0, 0])
  assert all(x.dtype == np.float32 for x in t)
  assert demos.subsampled_sizes(LENGTHS, 3).sum() == 4


def test_select_factor_above_episode_length(saved):
  d = demos.load_demos(saved)
  # ς = 5, first 2 episodes (T = 5, 3): one row each; offsets from [0, 5) and
  # [0, 3): seed 1 draws 2 and 1 -> rows 2 and 5 + 1 = 6.
  t = demos.select(d, 2, 5, 1)
  np.testing.assert_array_equal(t.observation[:, 0], [2, 6])


def test_select_all_and_first_n(saved):
  d = demos.load_demos(saved)
  t = demos.select(d, 3, 1, 0)
  np.testing.assert_array_equal(t.observation, d.observations)
  np.testing.assert_array_equal(t.truncation, d.truncations)
  t = demos.select(d, 1, 1, 0)   # the first episode, rows 0..4, terminal end
  np.testing.assert_array_equal(t.observation[:, 0], [0, 1, 2, 3, 4])
  np.testing.assert_array_equal(t.termination, [0, 0, 0, 0, 1])


def test_select_size_is_seed_independent_and_offsets_vary(saved):
  d = demos.load_demos(saved)
  firsts = set()
  for seed in range(20):
    t = demos.select(d, 3, 2, seed)
    # counts 5 // 2 + 3 // 2 + 7 // 2 = 2 + 1 + 3 = 6
    assert t.observation.shape == (6, 2)
    rows = t.observation[:, 0].astype(int)
    assert rows[1] - rows[0] == 2 and rows[2] in (5, 6)
    firsts.add(int(rows[0]))
  assert firsts == {0, 1}


def test_select_accepts_jax_keys(saved):
  d = demos.load_demos(saved)
  a = demos.select(d, 3, 2, jax.random.key(7))
  b = demos.select(d, 3, 2, jax.random.PRNGKey(7))
  np.testing.assert_array_equal(a.observation, b.observation)
  c = demos.select(d, 3, 2, np.array([0, 7], np.uint32))
  np.testing.assert_array_equal(a.observation, c.observation)


@pytest.mark.parametrize("n,s,match", [
    (4, 1, "asked for 4 trajectories but the demos \\(hopper\\) hold only 3"),
    (0, 1, "num_trajectories must be >= 1"),
    (1, 0, "subsample must be >= 1"),
    (1.5, 1, "num_trajectories must be an int"),
])
def test_select_errors(saved, n, s, match):
  d = demos.load_demos(saved)
  with pytest.raises(demos.DemoError, match=match):
    demos.select(d, n, s, 0)


def test_select_bad_key(saved):
  d = demos.load_demos(saved)
  with pytest.raises(demos.DemoError, match="key_or_seed"):
    demos.select(d, 1, 1, "seed")


# ---------------------------------------------------------------------------
# sample_expert.


def test_sample_expert_matches_randint_and_jit_vmap(saved):
  expert = demos.select(demos.load_demos(saved), 3, 1, 0)
  key = jax.random.key(5)
  got = demos.sample_expert(expert, key, 64)
  idx = np.asarray(jax.random.randint(key, (64,), 0, N))
  np.testing.assert_array_equal(got.observation, expert.observation[idx])
  np.testing.assert_array_equal(got.termination, expert.termination[idx])
  jitted = jax.jit(demos.sample_expert, static_argnums=2)(expert, key, 64)
  np.testing.assert_array_equal(jitted.observation, got.observation)
  keys = jax.random.split(key, 3)
  batched = jax.vmap(lambda k: demos.sample_expert(expert, k, 64))(keys)
  assert batched.observation.shape == (3, 64, 2)
  np.testing.assert_array_equal(
      batched.action[1], demos.sample_expert(expert, keys[1], 64).action)


def test_sample_expert_covers_rows_uniformly(saved):
  expert = demos.select(demos.load_demos(saved), 3, 1, 0)
  got = demos.sample_expert(expert, jax.random.key(0), 15_000)
  counts = np.bincount(np.asarray(got.observation[:, 0]).astype(int),
                       minlength=N)
  # 1000 expected per row; binomial std ~ 31, so 6 sigma = 190.
  assert counts.min() > 810 and counts.max() < 1190


# ---------------------------------------------------------------------------
# Fuzz: mutated files raise DemoError or load exactly the original.


def _valid_bytes(tmp_dir):
  a = make_arrays()
  ids = a.pop("episode_ids")
  demos.save_demos(tmp_dir, a, ids, META)
  return (tmp_dir / demos.DEMOS_FILE).read_bytes()


def _mutate_arrays(data, original):
  a = {k: v.copy() for k, v in original.items()}
  field = data.draw(st.sampled_from(demos.FIELDS))
  kind = data.draw(st.sampled_from(["dtype", "shape", "nan", "drop_row"]))
  if kind == "dtype":
    dtype = data.draw(st.sampled_from(
        [np.float16, np.float64, np.int8, np.int64, np.uint8, np.bool_,
         np.complex64]))
    a[field] = a[field].astype(dtype)
  elif kind == "shape":
    a[field] = a[field].reshape(-1) if a[field].ndim == 2 else a[field][:, None]
  elif kind == "nan":
    if a[field].dtype.kind != "f":
      a[field] = a[field].astype(np.float32)
    flat = a[field].reshape(-1)
    flat[data.draw(st.integers(0, flat.size - 1))] = data.draw(
        st.sampled_from([np.nan, np.inf, -np.inf]))
  else:
    a[field] = np.delete(a[field], data.draw(st.integers(0, N - 1)), axis=0)
  buf = io.BytesIO()
  np.savez(buf, **a)
  lossless = (kind == "dtype" and (
      (field == "episode_ids" and np.dtype(dtype).kind in "iu")
      or (field in ("terminations", "truncations") and dtype == np.bool_)))
  return buf.getvalue(), lossless


def _mutate_bytes(data, raw):
  kind = data.draw(st.sampled_from(["truncate", "corrupt"]))
  if kind == "truncate":
    return raw[:data.draw(st.integers(0, len(raw) - 1))]
  raw = bytearray(raw)
  for _ in range(data.draw(st.integers(1, 4))):
    pos = data.draw(st.integers(0, len(raw) - 1))
    raw[pos] ^= data.draw(st.integers(1, 255))
  return bytes(raw)


@hypothesis.settings(max_examples=100, deadline=None, derandomize=True,
                     suppress_health_check=[hypothesis.HealthCheck.too_slow])
@hypothesis.given(data=st.data())
def test_fuzz_loader_raises_demo_error_or_loads_original(tmp_path_factory,
                                                         data):
  directory = tmp_path_factory.mktemp("fuzz")
  raw = _valid_bytes(directory)
  original = make_arrays()
  if data.draw(st.booleans()):
    mutated, lossless = _mutate_bytes(data, raw), None
  else:
    mutated, lossless = _mutate_arrays(data, original)
  (directory / demos.DEMOS_FILE).write_bytes(mutated)
  try:
    d = demos.load_demos(directory)
  except demos.DemoError as e:
    hypothesis.event("DemoError")
    assert str(directory / demos.DEMOS_FILE) in str(e)
    assert not lossless, "a lossless re-typing must load"
    return
  hypothesis.event("loaded")
  # Loaded: must be exactly the original data. The only array-level mutations
  # allowed to load are lossless: integer re-typing of episode_ids, bool flags.
  assert lossless is not False, "a lossy array mutation loaded"
  for field in demos.FIELDS:
    np.testing.assert_array_equal(getattr(d, field), original[field])

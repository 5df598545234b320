"""One config resolution (swil_jax/presets.py: `resolve`, `with_env_defaults`) for the CLI,
train() and the experiments: the same run from either path writes the same config.json; env
presets and named presets are separate tables; `--preset <env>` is refused."""
import dataclasses
import json

import pytest

from swil_jax import cli, config, presets, train
from swil_jax.config import ConfigError, EnvConfig, TrainConfig


class _Stop(Exception):
  """Raised where a run would start its init program: config.json is written by then."""


def _stop_after_config_json(monkeypatch):
  """train() as it is up to the run directory's config.json (the config's resolution,
  validation, the demos, env, reward and learner build, RunDir), stopped before the init
  program and the chunk compile. The abstract state (jax.eval_shape of init: ~30 s of MJX
  tracing on this CPU) and its memory check are skipped: they feed no config.json field."""
  real_build, real_eval_shape = train._build, train.jax.eval_shape

  def build(*args, **kwargs):
    prog = real_build(*args, **kwargs)
    monkeypatch.setattr(train.jax, "eval_shape", lambda *a, **k: None)
    return prog

  def stop(*args, **kwargs):
    monkeypatch.setattr(train.jax, "eval_shape", real_eval_shape)
    raise _Stop
  monkeypatch.setattr(train, "_build", build)
  monkeypatch.setattr(train, "check_memory", lambda *args, **kwargs: 0)
  monkeypatch.setattr(train, "_restore_or_init", stop)


def _record(run_dir):
  """config.json less its creation time."""
  record = json.loads((run_dir / "config.json").read_text())
  record.pop("created")
  return record


def test_cli_and_train_write_the_same_config_json(tmp_path, monkeypatch, capsys):
  """`python -m swil_jax.train --env walker2d --total_steps 6000 --out a` (cli.main) and
  `train(TrainConfig(env=EnvConfig(name="walker2d"), total_steps=6000))`: one run, the env
  preset's 128 envs in both."""
  _stop_after_config_json(monkeypatch)
  with pytest.raises(_Stop):
    cli.main(["--env", "walker2d", "--total_steps", "6000", "--out", str(tmp_path / "a")])
  with pytest.raises(_Stop):
    train.train(TrainConfig(env=EnvConfig(name="walker2d"), total_steps=6000),
                out_dir=str(tmp_path / "b"))
  a, b = _record(tmp_path / "a"), _record(tmp_path / "b")
  assert a == b
  assert a["config"]["num_envs"] == 128 and a["config"]["env"]["backend"] == "mjx"


@pytest.mark.parametrize("argv, message", [
    (["--preset", "hopper"], "--preset 'hopper' is an env, not a preset: choose it with --env "
                             "hopper (its env preset, num_envs=128, then applies by itself); "
                             "valid presets: fast, authors, max-sw, cpu, probe"),
    (["--preset", "point_goal"], "choose it with --env point_goal"),
    (["--preset", "gpu9"], "unknown preset 'gpu9'; valid: fast, authors, max-sw, cpu, probe")])
def test_preset_that_is_an_env_is_refused(argv, message, monkeypatch, capsys):
  """Refused by the CLI before train() is called (tests/test_train.py's BAD_ARGS also shows
  that nothing is compiled)."""
  def never(*args, **kwargs):
    raise AssertionError("train() was called")
  monkeypatch.setattr(train, "train", never)
  with pytest.raises(SystemExit) as e:
    cli.main(argv)
  assert e.value.code == 2 and message in capsys.readouterr().err


def test_env_presets_and_named_presets_are_apart():
  """No name in both tables; the fallback sets only fields whose default is None ("the
  env's"), and each such field's help names every env preset's value of it; every env
  preset is a valid config on its own."""
  assert not set(presets.ENV_PRESETS) & set(presets.PRESETS)
  assert set(presets.ENV_PRESETS) <= set(config.ENV_NAMES)
  default = TrainConfig()
  help_of = {f.name: f.metadata.get("help", "") for f in dataclasses.fields(TrainConfig)}
  assert all(getattr(default, field) is None for field in presets.ENV_FALLBACK)
  for env, values in presets.ENV_PRESETS.items():
    assert config.config_from_dict(presets.env_preset(env)).env.name == "hopper"
    for field, value in values.items():
      if not isinstance(value, dict) and getattr(default, field) is None:
        assert f"{value} for" in help_of[field] and env in help_of[field], (env, field)


def test_nested_env_preset_is_the_lowest_layer(monkeypatch):
  """An env preset's nested fields reach the CLI's config of that env, under every other
  layer (a flag that names the dataclass default wins too), whichever layer names the env;
  another env and a TrainConfig built by hand do not get them."""
  monkeypatch.setitem(presets.ENV_PRESETS, "walker2d", {
      "num_envs": 128, "buffer_size": 5000, "reward": {"form": "potential"},
      "disc": {"bounded": False}})
  cfg = presets.resolve(env="walker2d")
  assert (cfg.num_envs, cfg.buffer_size, cfg.reward.form, cfg.disc.bounded) == (
      128, 5000, "potential", False)
  ns = cli.build_parser().parse_args(["--env", "walker2d", "--reward.form", "replacement"])
  cfg = cli.config_from_args(ns)
  assert (cfg.reward.form, cfg.buffer_size, cfg.disc.bounded) == ("replacement", 5000, False)
  cfg = presets.resolve(env="walker2d", preset="authors")   # authors: bounded, form unset
  assert (cfg.reward.form, cfg.disc.bounded, cfg.reward.relabel) == ("potential", True, False)
  cfg = presets.resolve(preset="cpu", overrides={"env": {"name": "walker2d"}})
  assert (cfg.num_envs, cfg.buffer_size, cfg.reward.form) == (16, 100_000, "potential")
  assert presets.resolve(env="hopper").reward.form == "replacement"
  by_hand = presets.with_env_defaults(TrainConfig(env=config.EnvConfig(name="walker2d")))
  assert (by_hand.num_envs, by_hand.reward.form, by_hand.buffer_size) == (
      128, "replacement", 1_000_000)
  with pytest.raises(ConfigError, match="its env preset, num_envs=128, buffer_size=5000, "
                                        "reward.form=potential, disc.bounded=False"):
    presets.named_preset("walker2d")


def test_resolve_precedence_and_env_defaults(tmp_path):
  """defaults < preset < config file < overrides (env= among them); then a field left None
  takes the final env's preset value, a given one stays."""
  f = tmp_path / "c.json"
  f.write_text(json.dumps({"env": {"name": "inverted_pendulum"}, "total_steps": 777,
                           "sac": {"batch_size": 32}}))
  cfg = presets.resolve(preset="cpu", config_file=str(f), overrides={"sac": {"batch_size": 8}})
  assert (cfg.env.name, cfg.env.backend, cfg.num_envs, cfg.total_steps, cfg.sac.batch_size) == (
      "inverted_pendulum", "positional", 16, 777, 8)
  cfg = presets.resolve(config_file=str(f))   # the file's env, not hopper's 128 envs
  assert (cfg.env.name, cfg.num_envs) == ("inverted_pendulum", 1)
  assert presets.resolve(env="walker2d", preset="fast").num_envs == 128
  assert presets.resolve(env="hopper", overrides={"num_envs": 1}).num_envs == 1
  assert presets.resolve(env="hopper", preset="probe").env.name == "hopper"
  # what the dataclasses leave None, train()'s first step fills: the CLI's config
  assert presets.with_env_defaults(TrainConfig()) == presets.resolve()
  assert presets.resolve().num_envs == 128   # hopper, the default env
  with pytest.raises(ConfigError, match="must hold a JSON object"):
    f.write_text("[1]")
    presets.resolve(config_file=str(f))


def test_main_job_config_is_the_probe_preset():
  """`python -m swil_jax.train --preset probe --no-progress` (README's main job): the probe
  preset as written, nothing of hopper's env preset."""
  ns = cli.build_parser().parse_args(["--preset", "probe", "--no-progress"])
  cfg = cli.config_from_args(ns)
  assert cfg == config.config_from_dict(presets.PRESETS["probe"])
  assert (cfg.env.name, cfg.num_envs) == ("point_goal", 4)

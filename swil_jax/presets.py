"""The presets and the one config resolution of a run: `resolve`, `with_env_defaults`.

Two tables, kept apart:
  ENV_PRESETS  per env, nested config overrides: the configuration that env's own checks
               support (docs/imitation_check.md). Two kinds of field in it:
               - a field whose dataclass default is None, "the env's" (num_envs):
                 `with_env_defaults` fills it from the preset of the config's own env name
                 (ENV_FALLBACK for an env without one) wherever a TrainConfig comes from;
                 train() runs it first.
               - any other field (the replay, SAC's, the projection net's, the reward's):
                 `resolve` puts the env preset under everything else, so --preset, --config
                 and flags override it. A TrainConfig built by hand keeps the dataclass
                 defaults there: `train(presets.resolve(env="humanoid"))` is the run of
                 `python -m swil_jax.train --env humanoid`, `train(TrainConfig(env=
                 EnvConfig(name="humanoid")))` that of the dataclass defaults on humanoid
                 (with the env's num_envs).
  PRESETS      the named presets (`--preset NAME`): nested dicts of config overrides.

`resolve` builds a TrainConfig as the CLI (swil_jax/cli.py), probe.py and experiments/ do:
the dataclass defaults < ENV_PRESETS[final env] < PRESETS[preset] < a JSON config file <
overrides (the CLI's flags; `env=` is one of them, env.name), then `with_env_defaults`.
Every key is a `config.TrainConfig` field: `config.config_from_dict` refuses any other.
"""
import dataclasses
import json
from typing import Any, Mapping, Optional

from swil_jax import config
from swil_jax.config import ConfigError, TrainConfig

# The GPU sizes of the MuJoCo locomotion envs: with the defaults (1M steps, UTD 1, batch
# 256, disc every 100 env steps, SxA; the SWIL settings of "authors" with unit atom
# weights, SAC batches relabelled with the current atoms and a spectrally normalized
# projection net: docs/imitation_check.md), 128 parallel envs on MJX.
ENV_PRESETS: dict[str, dict[str, Any]] = {
    name: {"num_envs": 128} for name in ("ant", "halfcheetah", "hopper", "walker2d")}
# humanoid ends an episode at a fall, and SAC's soft reward r + alpha H (H ~ -17) makes an
# early fall pay unless r is large and positive on the policy's own transitions. Eq. (5)
# relabelled against atoms drawn from the same replay pays ~0.002 there: with the defaults
# SWIL does what its zeroed control does (0.05-0.11 of the demos for 700k steps). The
# Kantorovich potential (>= 0 on the policy's support, growing toward the demos) on an
# unbounded slice measured in its own std, with the projection's inputs standardized by the
# demos' statistics (244-dim observations up to 118), pays 2.6-3.9 per step, and SWIL
# reaches 0.82 of the demos (mean of the last 5 evaluations to 909k env steps, 2 seeds) at
# 16 envs with the 1M replay, 0.65 at 128 envs (5 seeds, evaluations swinging 0.03-0.95);
# docs/imitation_check.md, "humanoid". The same reward as a shared default fails walker2d's
# check (0.68: it walks at 0.6 of the demos' speed), so it is humanoid's alone.
ENV_PRESETS["humanoid"] = {
    "num_envs": 16, "buffer_size": 1_000_000, "disc": {"bounded": False},
    "reward": {"form": "potential", "standardize": True, "normalize_features": True}}
# The same fields for an env without an entry in ENV_PRESETS (the small test and probe envs).
ENV_FALLBACK: dict[str, Any] = {"num_envs": 1}

PRESETS: dict[str, dict[str, Any]] = {
    # GPU table runs (experiments/table1.py --preset fast): the paper's replay ratio
    # (UTD 1 x batch 256 = 256 samples per env step) as UTD 0.25 x batch 1024, i.e. 4x
    # fewer sequential SAC updates; eval every 100k steps.
    "fast": {"utd_ratio": 0.25, "sac": {"batch_size": 1024}, "eval_every": 100_000},
    # The SWIL authors' pipeline (docs/references.md; iov9000/leanrl at 0f6d888): BCE surrogate
    # with expert labelled 0, one bounded (tanh) projection, right-neighbour reward with
    # 1/n atom weights computed once at collection and stored, no reward standardization,
    # no spectral norm, alpha at the q lr, actor every 2nd SAC update, UTD 1.
    "authors": {"disc": {"loss": "bce", "expert_label": 0, "bounded": True, "num_slices": 1,
                         "spectral_norm": False},
                "reward": {"rule": "right", "atom_weight": "1/n", "relabel": False,
                           "standardize": False},
                "sac": {"alpha_lr": None, "policy_delay": 2}, "utd_ratio": 1.0},
    # SWIL with the max-SW discriminator loss on 10 unbounded slices, the nearest rule,
    # standardized slices, SAC batches relabelled with the current atoms, alpha lr 3e-4, no
    # policy delay: the configuration of the probe learning checks
    # (tests/test_learning_check.py) and of the ablation's max-sw rows; on hopper it
    # imitates less reliably than the defaults (experiments/results/imitation_ablation.md).
    "max-sw": {"disc": {"loss": "max_sw", "expert_label": 1, "bounded": False,
                              "num_slices": 10, "spectral_norm": False},
                     "reward": {"rule": "nearest", "relabel": True, "standardize": True},
                     "sac": {"alpha_lr": 3e-4, "policy_delay": 1}},
    # CPU-sized: finishes in minutes on 2 cores and shows learning.
    "cpu": {"env": {"backend": "positional"}, "num_envs": 16, "total_steps": 60_000,
            "utd_ratio": 0.25, "learning_starts": 2_000, "buffer_size": 100_000,
            "log_every": 4_000, "eval_every": 8_000, "checkpoint_every": 20_000,
            "eval_episodes": 4},
    # SWIL that imitates in ~2 min on a CPU, with controls that fail: the probe
    # env point_goal (swil_jax/probe.py; its 4 scripted demos ship in data/point_goal),
    # 9000 env steps, and the authors' pipeline changed where it failed on this probe:
    # the Kantorovich-potential reward on standardized, unbounded slices with unit
    # weights, the state space X = S, and a projection-net update every 4 env steps.
    # tests/test_learning_check.py runs it with 128 x 128 SAC nets (probe.swil_check_config).
    "probe": {"env": {"name": "point_goal", "backend": "positional", "episode_length": 50},
              "algo": "swil", "num_demos": 4, "num_envs": 4, "total_steps": 9000,
              "learning_starts": 256, "log_every": 500, "eval_every": 500,
              "checkpoint_every": 3000, "eval_episodes": 8, "buffer_size": 10_000,
              "utd_ratio": 1.0,
              "sac": {"batch_size": 64, "alpha_lr": None, "policy_delay": 2},
              "disc": {"batch_size": 64, "loss": "bce", "expert_label": 0, "bounded": False,
                       "num_slices": 1, "update_every": 4, "spectral_norm": False},
              "reward": {"num_atoms": 64, "form": "potential", "space": "s",
                         "standardize": True, "atom_weight": "unit", "rule": "right",
                         "relabel": False}},
}


def env_preset(env: str) -> dict[str, Any]:
  """The nested overrides of `env`'s preset: ENV_FALLBACK, then ENV_PRESETS[env] over it."""
  return config.merge(ENV_FALLBACK, ENV_PRESETS.get(env, {}))


def _none_fields(values: Mapping[str, Any]) -> dict[str, Any]:
  """The top-level entries of `values` whose TrainConfig default is None (num_envs)."""
  default = TrainConfig()
  return {k: v for k, v in values.items()
          if not isinstance(v, dict) and getattr(default, k) is None}


def with_env_defaults(cfg: TrainConfig) -> TrainConfig:
  """`cfg` with every top-level field left None that an env preset sets (num_envs) taken
  from ENV_PRESETS[cfg.env.name], else ENV_FALLBACK; a field given a value keeps it. The
  same fill whatever path built the config: train() and `validation.validate` call this
  first. (The env preset's other fields are `resolve`'s lowest layer.)"""
  values = _none_fields(env_preset(cfg.env.name))
  changes = {k: v for k, v in values.items() if getattr(cfg, k) is None}
  return dataclasses.replace(cfg, **changes) if changes else cfg


def _flat(d: Mapping[str, Any], prefix: str = "") -> list[str]:
  """`d`'s leaves as "dotted.key=value" strings, for messages."""
  out = []
  for k, v in d.items():
    out += _flat(v, f"{prefix}{k}.") if isinstance(v, dict) else [f"{prefix}{k}={v}"]
  return out


def named_preset(name: str) -> dict[str, Any]:
  """The overrides of the named preset `name`; ConfigError naming the valid presets when
  it is none, and saying to use --env when `name` is an env."""
  if name in PRESETS:
    return PRESETS[name]
  valid = ", ".join(PRESETS)
  if name in config.ENV_NAMES:
    values = ", ".join(_flat(env_preset(name)))
    raise ConfigError(f"--preset {name!r} is an env, not a preset: choose it with --env {name} "
                      f"(its env preset, {values}, then applies by itself); valid presets: "
                      f"{valid}")
  raise ConfigError(f"unknown preset {name!r}; valid: {valid} (an env is chosen with --env)")


def read_config_file(path: str) -> dict[str, Any]:
  """The nested overrides of a JSON config file (`--config FILE`); ConfigError if unreadable."""
  try:
    with open(path) as f:
      data = json.load(f)
  except (OSError, json.JSONDecodeError) as e:
    raise ConfigError(f"cannot read --config {path}: {e}")
  if not isinstance(data, dict):
    raise ConfigError(f"--config {path} must hold a JSON object of config overrides, got "
                      f"{type(data).__name__}")
  return data


def resolve(*, env: Optional[str] = None, preset: Optional[str] = None,
            config_file: Optional[str] = None, overrides: Optional[Mapping[str, Any]] = None
            ) -> TrainConfig:
  """The run's TrainConfig: the dataclass defaults < ENV_PRESETS[env] < PRESETS[preset] <
  the JSON `config_file` < `overrides` (nested dicts, e.g. {"sac": {"batch_size": 64}};
  `env` sets env.name among them, as the CLI's --env does), where env is the env name the
  layers above it give (so `--preset probe` runs point_goal with no env preset but its own
  fallback), then `with_env_defaults`. ConfigError for an unknown preset (an env name
  included), an unreadable file or an unknown key."""
  merged: dict[str, Any] = {}
  if preset is not None:
    merged = config.merge(merged, named_preset(preset))
  if config_file:
    merged = config.merge(merged, read_config_file(config_file))
  merged = config.merge(merged, dict(overrides or {}))
  if env is not None:
    merged = config.merge(merged, {"env": {"name": env}})
  name = merged.get("env", {}).get("name", config.EnvConfig().name)
  if not isinstance(name, str):
    raise ConfigError(f"env.name must be a string, got {name!r}")
  return with_env_defaults(config.config_from_dict(config.merge(env_preset(name), merged)))

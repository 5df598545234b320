"""Checking a config without compiling anything: `validate(cfg, seeds=)`.

A rule of one field lives in that field's metadata (swil_jax/config.py, `_opt`: "choices",
"minimum", "exclusive_minimum", "maximum", "finite"), and `check_fields` checks all of
them in one loop over `config.leaf_fields`. The rules that relate fields are the code of
`validate` below, and of `check_replay` for a learner with a replay buffer (a batch that
must fit it, the prefill that must fill a batch, ...). The rules that need the devices
(shard_envs: sizes that split evenly) live in `swil_jax.sharding.plan`;
`swil_jax.train.validate` runs all three, as the algorithm's row (swil_jax/algorithms.py)
says.

Records layer (docs/architecture.md): imports config and presets (the env's values of the
fields left None, `presets.with_env_defaults`).
"""
import math
import numbers
import types
import typing
from typing import Any, Mapping, Sequence

from swil_jax import presets
from swil_jax.config import (BaselineConfig, BCConfig, ConfigError, TrainConfig, field_value,
                             leaf_fields, update_batch_formula, update_batch_size)

# The metadata keys of a field's bounds (config._opt).
_BOUND_KEYS = ("minimum", "exclusive_minimum", "maximum", "finite")


def choice_error(label: str, value: Any, choices: tuple) -> str:
  """The message for a value outside a field's choices (one line)."""
  if all(isinstance(c, str) for c in choices):
    return f"unknown {label} {value!r}; valid: {', '.join(choices)}"
  return f"{label} must be {' or '.join(map(str, choices))}, got {value!r}"


def _bound_words(metadata: Mapping[str, Any], integer: bool) -> str:
  """What a field's bounds ask for, as `check_fields`' messages say it ("a positive
  integer", "in (0, 1]", "finite"); "" for a field without bounds."""
  low, above, high = (metadata.get(k) for k in _BOUND_KEYS[:3])
  noun = "integer" if integer else "number"
  if high is not None and (low is not None or above is not None):
    left = f"[{low:g}" if low is not None else f"({above:g}"
    return f"in {left}, {high:g}]"
  if high is not None:
    return f"a {noun} <= {high:g}"
  if (integer and low == 1) or above == 0:
    return f"a positive {noun}"
  if integer and low == 0:
    return "a non-negative integer"
  if low is not None:
    return f"an integer >= {low:g}" if integer else f"a finite number >= {low:g}"
  if above is not None:
    return f"a {noun} > {above:g}"
  return "finite" if metadata.get("finite") else ""


def _within(value: Any, metadata: Mapping[str, Any], integer: bool) -> bool:
  """Whether one value keeps the bounds of `metadata` (and is an int / a finite real)."""
  if isinstance(value, bool) or not isinstance(value, numbers.Real):
    return False
  if integer:
    if not isinstance(value, numbers.Integral):
      return False
  elif not math.isfinite(value):
    return False
  low, above, high = (metadata.get(k) for k in _BOUND_KEYS[:3])
  return ((low is None or value >= low) and (above is None or value > above)
          and (high is None or value <= high))


def _scalar_type(hint: Any) -> Any:
  """int or float of a field's type hint: X of Optional[X], the entries' type of a tuple."""
  if typing.get_origin(hint) in (typing.Union, types.UnionType):
    hint = next(a for a in typing.get_args(hint) if a is not type(None))
  if typing.get_origin(hint) is tuple:
    hint = typing.get_args(hint)[0]
  return hint


def check_fields(cfg: Any, prefix: str = "") -> None:
  """Every leaf field of `cfg` (a TrainConfig, or one section with its `prefix`, "bc.")
  against its metadata: "choices", then the bounds (of each entry, for a tuple field; a
  None value is not checked). ConfigError naming the field (by its alias, `env`, where it
  has one)."""
  for leaf in leaf_fields(cfg, prefix):
    meta = leaf.field.metadata
    label = meta.get("alias", leaf.name)
    choices = meta.get("choices")
    if choices is not None and leaf.value not in choices:
      raise ConfigError(choice_error(label, leaf.value, choices))
    if leaf.value is None or not any(k in meta for k in _BOUND_KEYS):
      continue
    integer = _scalar_type(leaf.hint) is int
    what = _bound_words(meta, integer)
    if isinstance(leaf.value, (tuple, list)):
      if not all(_within(v, meta, integer) for v in leaf.value):
        raise ConfigError(f"every entry of {label} must be {what}, got {leaf.value!r}")
    elif not _within(leaf.value, meta, integer):
      raise ConfigError(f"{label} must be {what}, got {leaf.value!r}")


def check_bc(b: BCConfig) -> None:
  """A bc section on its own (learners/bc.py's entry points that take one): its fields'
  choices and bounds, `check_fields` with the "bc." prefix. `validate` checks the
  TrainConfig's section in its own loop."""
  check_fields(b, "bc.")


def check_baselines(b: BaselineConfig) -> None:
  """A baselines section on its own (rewards/baselines.py's `baseline_config`): its fields'
  choices and bounds, `check_fields` with the "baselines." prefix. `validate` checks the
  TrainConfig's section in its own loop."""
  check_fields(b, "baselines.")


def _need(ok: bool, msg: str) -> None:
  if not ok:
    raise ConfigError(msg)


def validate(cfg: TrainConfig, *, seeds: int = 1) -> None:
  """Checks a config without compiling anything. Raises ConfigError naming the field.

  Every field's own rules (`check_fields`, from the metadata), then the rules that relate
  fields whatever the learner. The replay rules (`check_replay`) and the rules that need
  the devices (`swil_jax.sharding.plan`) depend on the algorithm's row of the table
  (swil_jax/algorithms.py); `swil_jax.train.validate` runs all of them. A field left None
  for the env to set (num_envs) is checked at the env's value.
  """
  cfg = presets.with_env_defaults(cfg)
  need = _need
  check_fields(cfg)
  need(isinstance(seeds, int) and seeds >= 1, f"seeds must be a positive integer, got {seeds!r}")
  need(cfg.disc.label_smoothing == 0.0 or cfg.disc.loss == "bce",
       f"disc.label_smoothing ({cfg.disc.label_smoothing}) smooths the bce loss's targets; "
       f"disc.loss {cfg.disc.loss!r} has none")
  need(not cfg.reward.absorbing or cfg.sac.discount < 1.0,
       f"reward.absorbing needs sac.discount < 1 (the absorbing tail is r_abs / (1 - gamma)), "
       f"got {cfg.sac.discount}")


def check_no_replay(cfg: TrainConfig, learner: str) -> None:
  """The rule of a learner without a replay buffer (PPO, BC): the prefill's own field,
  prefill_actions, has nothing to act on, so a value other than its default is refused
  rather than ignored. ConfigError naming the field."""
  default = field_value(TrainConfig(), "prefill_actions")
  _need(cfg.prefill_actions == default,
        f"prefill_actions ({cfg.prefill_actions!r}) chooses the replay prefill's actions; "
        f"algo {cfg.algo!r} (the {learner} learner) has no replay buffer: leave it at "
        f"{default!r}")


def check_replay(cfg: TrainConfig, update_batch_fields: Sequence[str]) -> None:
  """The rules of a learner that samples a replay buffer (`pipeline.Learner.replay`): its
  slots, its prefill (learning_starts) against the SAC batch and the imitation update batch
  (the max of the algorithm's `update_batch_fields`), the budget. ConfigError naming the
  field; a field left None for the env is checked at the env's value."""
  cfg = presets.with_env_defaults(cfg)
  need = _need
  need(cfg.buffer_size <= 2**31 - 1,
       f"buffer_size ({cfg.buffer_size}) must be at most 2**31 - 1: replay slots are int32")
  need(cfg.buffer_size >= cfg.num_envs,
       f"buffer_size ({cfg.buffer_size}) must hold one step of all envs (num_envs={cfg.num_envs})")
  prefill = math.ceil(cfg.learning_starts / cfg.num_envs) * cfg.num_envs
  need(cfg.sac.batch_size <= cfg.buffer_size,
       f"sac.batch_size ({cfg.sac.batch_size}) is larger than buffer_size ({cfg.buffer_size})")
  update_batch = update_batch_size(update_batch_fields, cfg)
  need(max(cfg.sac.batch_size, update_batch) <= max(prefill, 1),
       f"learning_starts ({cfg.learning_starts}) must fill at least one batch: "
       + ", ".join(f"{f}={field_value(cfg, f)}"
                   for f in ("sac.batch_size", *update_batch_fields)))
  need(cfg.total_steps > prefill,
       f"total_steps ({cfg.total_steps}) must exceed the prefill of learning_starts ({prefill})")
  need(update_batch <= cfg.buffer_size,
       f"the imitation update batch {update_batch_formula(update_batch_fields)} = "
       f"{update_batch} is larger than buffer_size ({cfg.buffer_size})")

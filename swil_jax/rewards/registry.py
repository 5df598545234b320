"""The registry of imitation algorithms: `--algo` name -> the reward it trains with.

An explicit table of the built-in rewards (no import-time registration): a reward module
that fails to import raises its own error here. The interface they implement is
swil_jax/rewards/interface.py; which config fields size each one's update batch is
`config.UPDATE_BATCH_FIELDS`, whose names must be this table's.
To add an algorithm: docs/architecture.md.
"""
from typing import Any, Callable

from swil_jax import config as config_lib
from swil_jax.rewards import baselines, swil
from swil_jax.rewards.interface import ImitationReward, make_ground_truth

# name -> factory(cfg: TrainConfig, obs_size, action_size) -> ImitationReward.
_FACTORIES: dict[str, Callable[[Any, int, int], ImitationReward]] = {
    "sac": lambda cfg, o, a: make_ground_truth(),
    "swil": swil.make_swil,
    "gail": baselines.make_gail,
    "gail-sn": baselines.make_gail_sn,
    "dac": baselines.make_dac,
    "airl": baselines.make_airl,
    "pwil": baselines.make_pwil,
    "gail-ppo": lambda cfg, o, a: baselines.make_gail_sn(cfg, o, a, name="gail-ppo"),
    "bc": baselines.make_bc_reward,
}
if tuple(sorted(_FACTORIES)) != config_lib.ALGORITHMS:
  raise ImportError(f"swil_jax.rewards.registry lists {sorted(_FACTORIES)} but "
                    f"config.ALGORITHMS is {config_lib.ALGORITHMS}: add the algorithm to both")


def algorithms() -> tuple[str, ...]:
  return tuple(sorted(_FACTORIES))


def make(name: str, cfg: Any, obs_size: int, action_size: int) -> ImitationReward:
  """Builds the named imitation reward for a TrainConfig."""
  if name not in _FACTORIES:
    raise ValueError(f"unknown algo {name!r}; valid: {', '.join(algorithms())}")
  imit = _FACTORIES[name](cfg, obs_size, action_size)
  want = config_lib.update_batch_size(name, cfg)
  if imit.uses_updates and imit.update_batch_size != want:
    raise AssertionError(
        f"{name}: the reward samples {imit.update_batch_size} per update but "
        f"config.UPDATE_BATCH_FIELDS says {config_lib.update_batch_formula(name)} = {want}")
  return imit

"""Frozen configuration dataclasses, named presets, reading and validating a config.

Everything that fixes a shape or a loop length lives here and is closed over by
`make_train`, so it is static under `jax.jit`. Derived values are properties.

This is the bottom layer (docs/architecture.md): it imports nothing of swil_jax, so
every other module may raise `ConfigError` and read the allowed-value lists below.
"""
import dataclasses
import math
import types as _types
import typing
from typing import Any, Optional

ENV_NAMES = ("ant", "halfcheetah", "hopper", "humanoid", "walker2d",
             "inverted_pendulum", "inverted_double_pendulum", "reacher",
             "point_goal")   # point_goal: a probe env for learning checks (swil_jax/probe.py)
BACKENDS = ("mjx", "positional", "generalized", "spring")
SPACES = ("s", "sa", "ss", "sas", "sas_absorbing")
DISC_LOSSES = ("max_sw", "bce")
REWARD_RULES = ("nearest", "right")       # swil_jax/reward.py: RULES
ATOM_WEIGHTS = ("unit", "1/n")
REWARD_FORMS = ("replacement", "transport", "potential")  # swil_jax/reward.py: FORMS
ACTIVATIONS = ("tanh", "relu", "elu", "silu")  # swil_jax/discriminator.py: _ACTIVATIONS

# The algorithms (`--algo`), each with the config fields whose max is its imitation update
# batch: the replay (and expert) samples of one discriminator / projection-net update, the
# `update_batch_size` of the reward that swil_jax/imitation.py builds (`make` checks that
# they agree). (): no imitation updates are scheduled.
UPDATE_BATCH_FIELDS: dict[str, tuple[str, ...]] = {
    "airl": ("disc.batch_size",),
    "bc": (),
    "dac": ("disc.batch_size",),
    "gail": ("disc.batch_size",),
    "gail-ppo": ("disc.batch_size",),   # samples of PPO's rollout, not of a replay buffer
    "gail-sn": ("disc.batch_size",),
    "pwil": (),
    "sac": (),
    "swil": ("disc.batch_size", "reward.num_atoms"),
}
ALGORITHMS = tuple(sorted(UPDATE_BATCH_FIELDS))
# Algorithms with their own learner (swil_jax/ppo.py, swil_jax/bc.py): no replay buffer.
OWN_LEARNER = ("gail-ppo", "bc")


class ConfigError(ValueError):
  """A bad configuration or command line, raised before anything is compiled."""


@dataclasses.dataclass(frozen=True)
class EnvConfig:
  """Which Brax env to build and how it is wrapped."""
  name: str = "hopper"
  backend: str = "mjx"
  episode_length: int = 1000
  action_repeat: int = 1


@dataclasses.dataclass(frozen=True)
class SACConfig:
  """Soft actor-critic (twin Q, target nets, automatic entropy tuning).

  Defaults follow the SWIL authors' SAC (REFERENCES.md): policy lr 3e-4, q lr
  1e-3, gamma 0.99, tau 0.005, batch 256.
  """
  policy_lr: float = 3e-4
  q_lr: float = 1e-3
  # Adam learning rate of log alpha; None ties it to q_lr (the authors' SAC).
  alpha_lr: Optional[float] = 3e-4
  discount: float = 0.99
  tau: float = 0.005
  batch_size: int = 256
  policy_hidden: tuple[int, ...] = (256, 256)
  q_hidden: tuple[int, ...] = (256, 256)
  init_alpha: float = 1.0
  # Target entropy = -target_entropy_scale * action_size.
  target_entropy_scale: float = 1.0
  # Multiplies the (ground-truth or imitation) reward before the TD target.
  reward_scale: float = 1.0
  normalize_observations: bool = False
  q_layer_norm: bool = False
  # Actor and temperature step on every policy_delay-th SAC update only (the critic
  # and the target nets on every one); the authors' SAC uses 2 (CleanRL lineage, which
  # then takes 2 actor steps at once; here it is one step, TD3-style).
  policy_delay: int = 1


@dataclasses.dataclass(frozen=True)
class DiscConfig:
  """Projection network g = psi o phi (feature MLP phi, linear head psi, K outputs)."""
  hidden: tuple[int, ...] = (128, 128)
  activation: str = "tanh"
  num_slices: int = 10          # K, the generalized slices
  learning_rate: float = 3e-4
  # "max_sw" (maximise the sliced distance, a non-default branch of the authors' code)
  # or "bce" (the paper's text and the authors' default "surr_loss": every slice output
  # is a logit of an expert-vs-policy classifier).
  loss: str = "max_sw"
  # bce: the label of expert samples (policy samples get 1 - expert_label). The
  # authors' code labels expert 0, policy 1, which (with `bounded`) puts the policy
  # atoms above the expert's; with reward.rule "right" that orientation decides the
  # sign of the reward's bias (swil_jax/reward.py: nearest_atom).
  expert_label: int = 1
  # A tanh after the linear head psi: projections bounded in [-1, 1] (authors' code).
  bounded: bool = False
  update_every: int = 100       # env steps between projection-net updates
  batch_size: int = 256         # replay and expert samples per update
  spectral_norm: bool = False
  gradient_penalty: float = 0.0  # coefficient on (|grad| - 1)^2 at interpolates


@dataclasses.dataclass(frozen=True)
class RewardConfig:
  """The sliced-Wasserstein atom-replacement reward."""
  # Measurable space X: s, sa, ss, sas, sas_absorbing. "sas_absorbing" only appends the
  # termination flag as a feature; the TD target still stops at termination (reward 0
  # after a fall). `absorbing` below is DAC's treatment of terminations.
  space: str = "sa"
  num_atoms: int = 256          # n, sorted atoms per slice (policy and expert)
  num_cached: int = 1           # Q, projection snapshots averaged in the reward
  replace_atoms: bool = False   # paper 3.4 "replacing atoms"
  scale: float = 1.0
  # Which policy atom a sample replaces: "nearest" (paper) or "right", the first atom
  # >= the sample (the authors' default "diff"; reward.py: nearest_atom).
  rule: str = "nearest"
  # "replacement": minus the change of W2^2 when the sample replaces its atom (eq. 5);
  # "transport": minus the sample's squared distance to the matched expert quantile
  # (smooth in x; the authors' non-default branch); "potential": minus the Kantorovich
  # potential of W2^2 (its first variation in the policy measure), shifted to 0 at the
  # worst policy atom, so >= 0 on the policy's support. reward.py: FORMS.
  form: str = "replacement"
  # Weight of one atom in the reward: "unit" (per-slice term (x-e)^2 - (a-e)^2) or
  # "1/n" (divided by n: the exact change of SW2^2; the authors' default).
  atom_weight: str = "unit"
  # True: SAC batches are relabelled with the current atoms at sample time. False: the
  # reward is computed once, when a transition is collected (with the atoms of that
  # moment), and stored in the replay buffer (the authors' code).
  relabel: bool = True
  # DAC's absorbing states (swil_jax/spaces.py): a terminal transition leads to an
  # absorbing self-loop with its own SWIL reward r_abs, whose discounted tail
  # gamma / (1 - gamma) * r_abs is added to the terminal step's reward; policy and
  # expert measures hold one absorbing sample per termination. False: the TD target
  # stops at termination (reward 0 afterwards).
  absorbing: bool = False
  # Added to every SWIL reward (after `scale`), per env step: offset > 0 is a survival
  # bonus. The SWIL reward averages ~0 while SAC's entropy term alpha * H turns negative
  # at the default target entropy (-|A|), so with fall terminations ending an episode
  # early can pay. A lever to test, not a fix: on hopper (CPU, 150k steps, 1 seed each,
  # experiments/results/diag/README.md) all of 0, 0.05, 0.2 dipped to ~230 mid-run and
  # ended at 257, 2111, 1074: too noisy to pick a default.
  offset: float = 0.0
  # Measure each slice in units of its (pooled policy + expert) atom std, so the reward
  # does not grow with the projection net's weights (the max-SW loss is unbounded).
  standardize: bool = True


@dataclasses.dataclass(frozen=True)
class BaselineConfig:
  """Baseline settings that TrainConfig does not carry; defaults follow the papers.

  Read from `cfg.baselines` when the TrainConfig has such a field, else these defaults.

  Attributes:
    dac_gradient_penalty: DAC's coefficient on (|grad_x logit| - 1)^2 (target norm 1).
    dac_entropy_coef: DAC's bonus on the mean Bernoulli entropy of D (loss -= coef * H).
    dac_reward: "logit" (log D - log(1-D), the DAC code's default) or "softplus"
      (-log(1-D), GAIL's).
    gail_entropy_coef: entropy bonus of GAIL, GAIL-SN and AIRL (0: none).
    reward_clip: if > 0, every adversarial reward is clipped to [-clip, clip] (for DAC,
      r(x) and r(x_abs) before the absorbing tail is added).
    pwil_alpha: PWIL's reward scale alpha.
    pwil_beta: PWIL's beta in exp(-beta * T / sqrt(d) * cost).
  """
  dac_gradient_penalty: float = 10.0
  dac_entropy_coef: float = 1e-3
  dac_reward: str = "logit"
  gail_entropy_coef: float = 0.0
  reward_clip: float = 0.0
  pwil_alpha: float = 5.0
  pwil_beta: float = 5.0

@dataclasses.dataclass(frozen=True)
class BCConfig:
  """Behaviour cloning settings (read from `cfg.bc` when the TrainConfig has it).

  Attributes:
    num_steps: gradient steps of a `--algo bc` run.
    steps_per_chunk: gradient steps per trainer chunk (one metrics line each).
    batch_size: demo transitions per step (sampled with replacement).
    learning_rate: Adam learning rate.
    loss: "mse" or "nll" (module docstring).
    fit_normalizer: feed the demo observations to an enabled SAC normalizer first.
  """
  num_steps: int = 10_000
  steps_per_chunk: int = 1_000
  batch_size: int = 256
  learning_rate: float = 1e-3
  loss: str = "mse"
  fit_normalizer: bool = True

@dataclasses.dataclass(frozen=True)
class PPOConfig:
  """PPO settings (read from `cfg.ppo` when the TrainConfig has it).

  The env count is `cfg.num_envs` and the budget `cfg.total_steps`; defaults here are
  SB3/Brax-style continuous-control settings for a 1M-step budget (use ~64 envs).
  """
  unroll_length: int = 32
  num_minibatches: int = 8
  num_epochs: int = 10
  discount: float = 0.99
  gae_lambda: float = 0.95
  clip_eps: float = 0.2
  entropy_coef: float = 1e-3
  value_coef: float = 0.5
  learning_rate: float = 3e-4
  max_grad_norm: float = 0.5
  value_hidden: tuple[int, ...] = (256, 256)
  reward_scale: float = 1.0
  normalize_advantages: bool = True
  # Running mean/std normalization of observations (the SAC state's Normalizer, also
  # applied by the saved policy, which keys off its count); overrides
  # cfg.sac.normalize_observations for PPO.
  normalize_observations: bool = True


@dataclasses.dataclass(frozen=True)
class TrainConfig:
  """The whole run. `total_steps` counts env steps summed over parallel envs."""
  env: EnvConfig = dataclasses.field(default_factory=EnvConfig)
  sac: SACConfig = dataclasses.field(default_factory=SACConfig)
  disc: DiscConfig = dataclasses.field(default_factory=DiscConfig)
  reward: RewardConfig = dataclasses.field(default_factory=RewardConfig)
  baselines: BaselineConfig = dataclasses.field(default_factory=BaselineConfig)
  bc: BCConfig = dataclasses.field(default_factory=BCConfig)
  ppo: PPOConfig = dataclasses.field(default_factory=PPOConfig)
  algo: str = "swil"
  demos: Optional[str] = None   # demo directory; None -> data/<env>
  num_demos: int = 1
  subsample: int = 1
  num_envs: int = 1
  total_steps: int = 1_000_000
  utd_ratio: float = 1.0        # gradient updates per env step
  learning_starts: int = 5000
  buffer_size: int = 1_000_000
  eval_every: int = 50_000
  eval_episodes: int = 10
  log_every: int = 10_000
  checkpoint_every: int = 100_000
  keep_checkpoints: int = 3
  seed: int = 0
  # Device layout (swil_jax/sharding.py): split the seed axis over all devices when
  # seeds % devices == 0, or (shard_envs) split one seed's envs, replay and SAC
  # batch over the devices with pmean-averaged gradients.
  shard_seeds: bool = True
  shard_envs: bool = False


# ----------------------------------------------------------------------------- presets

PRESETS: dict[str, dict[str, Any]] = {
    # GPU presets: the paper's settings (1M steps, UTD 1, batch 256, K = 10, disc every 100
    # env steps, SxA) with 128 parallel envs on MJX.
    "ant": {"env": {"name": "ant"}, "num_envs": 128},
    "halfcheetah": {"env": {"name": "halfcheetah"}, "num_envs": 128},
    "hopper": {"env": {"name": "hopper"}, "num_envs": 128},
    "humanoid": {"env": {"name": "humanoid"}, "num_envs": 128},
    "walker2d": {"env": {"name": "walker2d"}, "num_envs": 128},
    # GPU table runs (experiments/table1.py --preset fast): the paper's replay ratio
    # (UTD 1 x batch 256 = 256 samples per env step) as UTD 0.25 x batch 1024, i.e. 4x
    # fewer sequential SAC updates; eval every 100k steps.
    "fast": {"utd_ratio": 0.25, "sac": {"batch_size": 1024}, "eval_every": 100_000},
    # The SWIL authors' pipeline (REFERENCES.md, iov9000/leanrl at 0f6d888): BCE surrogate
    # with expert labelled 0, one bounded (tanh) projection, right-neighbour reward with
    # 1/n atom weights computed once at collection and stored, no reward standardization,
    # alpha at the q lr, actor every 2nd SAC update, UTD 1.
    "authors": {"disc": {"loss": "bce", "expert_label": 0, "bounded": True, "num_slices": 1},
                "reward": {"rule": "right", "atom_weight": "1/n", "relabel": False,
                           "standardize": False},
                "sac": {"alpha_lr": None, "policy_delay": 2}, "utd_ratio": 1.0},
    # CPU-sized: finishes in minutes on 2 cores and shows learning.
    "cpu": {"env": {"backend": "positional"}, "num_envs": 16, "total_steps": 60_000,
            "utd_ratio": 0.25, "learning_starts": 2_000, "buffer_size": 100_000,
            "log_every": 4_000, "eval_every": 8_000, "checkpoint_every": 20_000,
            "eval_episodes": 4},
    # SWIL that imitates in ~2 min on a CPU, with controls that fail (issue 13): the probe
    # env point_goal (swil_jax/probe.py; its 4 scripted demos ship in data/point_goal),
    # 9000 env steps, and the authors' pipeline changed where it failed on this probe:
    # the Kantorovich-potential reward on standardized, unbounded slices with unit
    # weights, the state space X = S, and a projection-net update every 4 env steps.
    # tests/test_learning_check.py (via probe.swil_check_config) runs exactly this.
    "probe": {"env": {"name": "point_goal", "backend": "positional", "episode_length": 50},
              "algo": "swil", "num_demos": 4, "num_envs": 4, "total_steps": 9000,
              "learning_starts": 256, "log_every": 500, "eval_every": 500,
              "checkpoint_every": 3000, "eval_episodes": 8, "buffer_size": 10_000,
              "utd_ratio": 1.0,
              "sac": {"batch_size": 64, "alpha_lr": None, "policy_delay": 2},
              "disc": {"batch_size": 64, "loss": "bce", "expert_label": 0, "bounded": False,
                       "num_slices": 1, "update_every": 4},
              "reward": {"num_atoms": 64, "form": "potential", "space": "s",
                         "standardize": True, "atom_weight": "unit", "rule": "right",
                         "relabel": False}},
}


def with_reward_factor(cfg: "TrainConfig", factor: float) -> "TrainConfig":
  """cfg with its whole SWIL reward (scale and offset) multiplied by `factor`: the
  learning checks' controls (0: reward zeroed, -1: sign-flipped)."""
  return dataclasses.replace(cfg, reward=dataclasses.replace(
      cfg.reward, scale=cfg.reward.scale * factor, offset=cfg.reward.offset * factor))


def merge(a: dict, b: dict) -> dict:
  """Nested dict `a` overridden by `b` (mappings merged key by key, other values replaced)."""
  out = dict(a)
  for k, v in b.items():
    out[k] = merge(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
  return out


# ----------------------------------------------------------------------------- from a dict

def _fields(cls) -> dict[str, dataclasses.Field]:
  return {f.name: f for f in dataclasses.fields(cls)}


def config_from_dict(d: dict[str, Any], base: Optional[TrainConfig] = None) -> TrainConfig:
  """Builds a TrainConfig from a nested dict; unknown keys raise ConfigError."""
  return _replace_nested(base or TrainConfig(), d, "")


def _replace_nested(obj: Any, d: dict[str, Any], prefix: str) -> Any:
  fields = _fields(type(obj))
  hints = typing.get_type_hints(type(obj))
  changes = {}
  for k, v in d.items():
    if k not in fields:
      raise ConfigError(f"unknown config key {prefix + k!r}; valid keys here: "
                        f"{', '.join(sorted(fields))}")
    cur = getattr(obj, k)
    if dataclasses.is_dataclass(cur):
      if not isinstance(v, dict):
        raise ConfigError(f"config key {prefix + k!r} must be a mapping, got {v!r}")
      changes[k] = _replace_nested(cur, v, prefix + k + ".")
    else:
      changes[k] = _coerce(v, hints[k], prefix + k)
  return dataclasses.replace(obj, **changes)


def _coerce(v: Any, hint: Any, name: str) -> Any:
  origin = typing.get_origin(hint)
  args = typing.get_args(hint)
  if origin in (typing.Union, getattr(_types, "UnionType", None)):
    if v is None or (isinstance(v, str) and v.lower() in ("none", "null", "")):
      return None
    hint = next(a for a in args if a is not type(None))
    origin, args = typing.get_origin(hint), typing.get_args(hint)
  try:
    if origin is tuple:
      if isinstance(v, str):
        v = [x for x in v.replace("[", "").replace("]", "").split(",") if x.strip()]
      return tuple(args[0](x) for x in v)
    if hint is bool:
      if isinstance(v, str):
        if v.lower() in ("true", "1", "yes"):
          return True
        if v.lower() in ("false", "0", "no"):
          return False
        raise ValueError(v)
      return bool(v)
    if hint is int:
      f = float(v)
      if isinstance(v, bool) or not f.is_integer():
        raise ValueError(v)
      return int(f)
    if hint is float:
      return float(v)
    if hint is str:
      return str(v)
  except (TypeError, ValueError):
    raise ConfigError(f"config key {name!r}: cannot read {v!r} as {getattr(hint, '__name__', hint)}")
  return v


# ----------------------------------------------------------------------------- validation

def _field(cfg: Any, dotted: str) -> Any:
  for part in dotted.split("."):
    cfg = getattr(cfg, part)
  return cfg


def update_batch_size(algo: str, cfg: TrainConfig) -> int:
  """Replay samples per imitation update of `algo` under `cfg` (0: it makes no updates)."""
  return max((_field(cfg, f) for f in UPDATE_BATCH_FIELDS[algo]), default=0)


def update_batch_formula(algo: str) -> str:
  """How `update_batch_size(algo, .)` reads the config, for messages."""
  fields = UPDATE_BATCH_FIELDS[algo]
  return fields[0] if len(fields) == 1 else f"max({', '.join(fields)})"


def validate(cfg: TrainConfig, *, seeds: int = 1) -> None:
  """Checks a config without compiling anything. Raises ConfigError naming the field.

  The rules that need the devices (shard_envs: sizes that split evenly) live in
  `swil_jax.sharding.plan`; `swil_jax.train.validate` runs both.
  """
  def need(ok: bool, msg: str):
    if not ok:
      raise ConfigError(msg)

  need(cfg.env.name in ENV_NAMES, f"unknown env {cfg.env.name!r}; valid: {', '.join(ENV_NAMES)}")
  need(cfg.env.backend in BACKENDS,
       f"unknown backend {cfg.env.backend!r}; valid: {', '.join(BACKENDS)}")
  need(cfg.algo in ALGORITHMS, f"unknown algo {cfg.algo!r}; valid: {', '.join(ALGORITHMS)}")
  need(cfg.reward.space in SPACES,
       f"unknown reward.space {cfg.reward.space!r}; valid: {', '.join(SPACES)}")
  need(cfg.disc.loss in DISC_LOSSES,
       f"unknown disc.loss {cfg.disc.loss!r}; valid: {', '.join(DISC_LOSSES)}")
  need(cfg.reward.rule in REWARD_RULES,
       f"unknown reward.rule {cfg.reward.rule!r}; valid: {', '.join(REWARD_RULES)}")
  need(cfg.reward.form in REWARD_FORMS,
       f"unknown reward.form {cfg.reward.form!r}; valid: {', '.join(REWARD_FORMS)}")
  need(cfg.reward.atom_weight in ATOM_WEIGHTS,
       f"unknown reward.atom_weight {cfg.reward.atom_weight!r}; valid: "
       f"{', '.join(ATOM_WEIGHTS)}")
  need(cfg.disc.expert_label in (0, 1),
       f"disc.expert_label must be 0 or 1, got {cfg.disc.expert_label!r}")
  need(not cfg.reward.absorbing or cfg.sac.discount < 1.0,
       f"reward.absorbing needs sac.discount < 1 (the absorbing tail is r_abs / (1 - gamma)), "
       f"got {cfg.sac.discount}")
  need(cfg.disc.activation in ACTIVATIONS,
       f"unknown disc.activation {cfg.disc.activation!r}; valid: {', '.join(ACTIVATIONS)}")
  need(isinstance(seeds, int) and seeds >= 1, f"seeds must be a positive integer, got {seeds!r}")
  positive = {
      "num_envs": cfg.num_envs, "total_steps": cfg.total_steps, "buffer_size": cfg.buffer_size,
      "eval_episodes": cfg.eval_episodes, "log_every": cfg.log_every,
      "eval_every": cfg.eval_every,
      "keep_checkpoints": cfg.keep_checkpoints, "num_demos": cfg.num_demos,
      "subsample": cfg.subsample, "env.episode_length": cfg.env.episode_length,
      "env.action_repeat": cfg.env.action_repeat, "sac.batch_size": cfg.sac.batch_size,
      "disc.num_slices": cfg.disc.num_slices, "disc.update_every": cfg.disc.update_every,
      "disc.batch_size": cfg.disc.batch_size, "reward.num_atoms": cfg.reward.num_atoms,
      "reward.num_cached": cfg.reward.num_cached, "sac.policy_delay": cfg.sac.policy_delay,
  }
  for name, v in positive.items():
    need(isinstance(v, int) and v >= 1, f"{name} must be a positive integer, got {v!r}")
  for name, v in {"utd_ratio": cfg.utd_ratio, "sac.policy_lr": cfg.sac.policy_lr,
                  "sac.q_lr": cfg.sac.q_lr,
                  "sac.alpha_lr": cfg.sac.q_lr if cfg.sac.alpha_lr is None else cfg.sac.alpha_lr,
                  "sac.init_alpha": cfg.sac.init_alpha, "disc.learning_rate": cfg.disc.learning_rate,
                  "sac.reward_scale": abs(cfg.sac.reward_scale)}.items():
    need(math.isfinite(v) and v > 0, f"{name} must be a positive number, got {v!r}")
  need(isinstance(cfg.checkpoint_every, int) and cfg.checkpoint_every >= 0,
       f"checkpoint_every must be a non-negative integer (0 = no checkpoints), got "
       f"{cfg.checkpoint_every!r}")
  need(cfg.learning_starts >= 0, f"learning_starts must be >= 0, got {cfg.learning_starts}")
  need(0.0 <= cfg.sac.discount <= 1.0, f"sac.discount must be in [0, 1], got {cfg.sac.discount}")
  need(0.0 < cfg.sac.tau <= 1.0, f"sac.tau must be in (0, 1], got {cfg.sac.tau}")
  need(cfg.disc.gradient_penalty >= 0.0,
       f"disc.gradient_penalty must be >= 0, got {cfg.disc.gradient_penalty}")
  need(all(h >= 1 for h in cfg.disc.hidden + cfg.sac.policy_hidden + cfg.sac.q_hidden),
       "hidden layer sizes must be positive")
  if cfg.algo in OWN_LEARNER:
    return  # no replay buffer / prefill; their learners validate their own settings
  need(cfg.buffer_size >= cfg.num_envs,
       f"buffer_size ({cfg.buffer_size}) must hold one step of all envs (num_envs={cfg.num_envs})")
  prefill = math.ceil(cfg.learning_starts / cfg.num_envs) * cfg.num_envs
  need(cfg.sac.batch_size <= cfg.buffer_size,
       f"sac.batch_size ({cfg.sac.batch_size}) is larger than buffer_size ({cfg.buffer_size})")
  update_batch = update_batch_size(cfg.algo, cfg)
  need(max(cfg.sac.batch_size, update_batch) <= max(prefill, 1),
       f"learning_starts ({cfg.learning_starts}) must fill at least one batch: "
       + ", ".join(f"{f}={_field(cfg, f)}"
                   for f in ("sac.batch_size",) + UPDATE_BATCH_FIELDS[cfg.algo]))
  need(cfg.total_steps > prefill,
       f"total_steps ({cfg.total_steps}) must exceed the prefill of learning_starts ({prefill})")
  need(update_batch <= cfg.buffer_size,
       f"the imitation update batch {update_batch_formula(cfg.algo)} = {update_batch} "
       f"is larger than buffer_size ({cfg.buffer_size})")
  need(math.isfinite(cfg.reward.scale), f"reward.scale must be finite, got {cfg.reward.scale!r}")
  need(math.isfinite(cfg.sac.target_entropy_scale),
       f"sac.target_entropy_scale must be finite, got {cfg.sac.target_entropy_scale!r}")

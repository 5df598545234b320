"""Frozen configuration dataclasses, named presets, reading and validating a config.

Everything that fixes a shape or a loop length lives here and is closed over by
`make_train`, so it is static under `jax.jit`. Derived values are properties.

Every leaf field carries its documentation in `dataclasses.field(metadata=...)` (see
`_opt`): "help" (its meaning), "choices" (the allowed values: the very tuples below, which
`validate` checks) and "alias" (a short flag). The CLI's `--help` (swil_jax/train.py) and
README's config table (`python -m swil_jax.config --readme README.md`) are both generated
from it by `flag_docs`.

This is the bottom layer (docs/architecture.md): it imports nothing of swil_jax, so
every other module may raise `ConfigError` and read the allowed-value lists below.
"""
import dataclasses
import math
import types as _types
import typing
from typing import Any, NamedTuple, Optional, Sequence

ENV_NAMES = ("ant", "halfcheetah", "hopper", "humanoid", "walker2d",
             "inverted_pendulum", "inverted_double_pendulum", "reacher",
             "point_goal")   # point_goal: a probe env for learning checks (swil_jax/probe.py)
BACKENDS = ("mjx", "positional", "generalized", "spring")
SPACES = ("s", "sa", "ss", "sas", "sas_absorbing")
DISC_LOSSES = ("max_sw", "bce")
EXPERT_LABELS = (0, 1)
REWARD_RULES = ("nearest", "right")       # swil_jax/rewards/sliced_wasserstein.py: RULES
ATOM_WEIGHTS = ("unit", "1/n")
REWARD_FORMS = ("replacement", "transport", "potential")  # rewards/sliced_wasserstein.py: FORMS
ACTIVATIONS = ("tanh", "relu", "elu", "silu")  # swil_jax/rewards/projection.py: _ACTIVATIONS
DAC_REWARDS = ("logit", "softplus")       # swil_jax/rewards/baselines.py
BC_LOSSES = ("mse", "nll")                # swil_jax/learners/bc.py

class Algorithm(NamedTuple):
  """One row of the algorithm table (`--algo NAME`): what a run of NAME builds.

  reward: its imitation reward, as "<module>.<factory>" of swil_jax/rewards/ (the factory
    is `(cfg, obs_size, action_size) -> ImitationReward`; rewards/registry.py resolves it).
  learner: "offpolicy" (the SAC scan of learners/offpolicy.py: replay buffer, SAC
    updates, imitation updates), or an own learner with no replay buffer: "ppo"
    (learners/ppo.py), "bc" (learners/bc.py).
  update_batch_fields: the config fields whose max is its imitation update batch (the
    replay and expert samples of one discriminator / projection-net update: the reward's
    `update_batch_size`, which `registry.make` checks); () when it makes no updates.
  reward_factors: whether train(reward_factors=...) may scale its reward per run (arms).
  help: its meaning in `--help` and README's config table.
  """
  reward: str
  learner: str
  update_batch_fields: tuple[str, ...]
  reward_factors: bool
  help: str


LEARNERS = ("offpolicy", "ppo", "bc")
# The algorithm table: the one place an algorithm is declared. The CLI's `--algo` choices
# and help, validation, the reward registry and the learner choice all read it.
ALGORITHM_TABLE: dict[str, Algorithm] = {
    "swil": Algorithm("swil.make_swil", "offpolicy", ("disc.batch_size", "reward.num_atoms"),
                      True, "this paper: the sliced-Wasserstein reward, on SAC"),
    "sac": Algorithm("interface.make_ground_truth", "offpolicy", (), False,
                     "SAC on the env's own reward: no imitation"),
    "gail": Algorithm("baselines.make_gail", "offpolicy", ("disc.batch_size",), False,
                      "GAIL on SAC"),
    "gail-sn": Algorithm("baselines.make_gail_sn", "offpolicy", ("disc.batch_size",), False,
                         "GAIL on SAC, spectrally normalised discriminator"),
    "dac": Algorithm("baselines.make_dac", "offpolicy", ("disc.batch_size",), False,
                     "DAC on SAC: absorbing states, gradient penalty"),
    "airl": Algorithm("baselines.make_airl", "offpolicy", ("disc.batch_size",), False,
                      "AIRL on SAC"),
    "pwil": Algorithm("baselines.make_pwil", "offpolicy", (), False,
                      "PWIL on SAC: a greedy Wasserstein coupling to the demos"),
    # its discriminator samples PPO's rollout, not a replay buffer
    "gail-ppo": Algorithm("baselines.make_gail_ppo", "ppo", ("disc.batch_size",), False,
                          "GAIL on PPO, spectrally normalised discriminator"),
    "bc": Algorithm("baselines.make_bc_reward", "bc", (), False,
                    "behaviour cloning of the demos: no env steps but its evaluations"),
}
ALGORITHMS = tuple(sorted(ALGORITHM_TABLE))


def algorithm(name: str) -> Algorithm:
  """The table's row for `name`; ConfigError naming the valid ones if unknown."""
  if name not in ALGORITHM_TABLE:
    raise ConfigError(f"unknown algo {name!r}; valid: {', '.join(ALGORITHMS)}")
  return ALGORITHM_TABLE[name]


def _algo_help() -> str:
  return "the algorithm: " + "; ".join(f"{n} ({a.help})" for n, a in ALGORITHM_TABLE.items())


# The arms of a controlled run (`--controls`; train(reward_factors=F, env_reward_factors=G)
# runs arm a with F[a] x the imitation reward + G[a] x the env's own reward, all arms with
# the same seeds in one program): name -> (F, G, what it is).
ARMS: dict[str, tuple[float, float, str]] = {
    "swil": (1.0, 0.0, "the reward as configured"),
    "zero": (0.0, 0.0, "reward zeroed (a control: SAC's entropy bonus alone)"),
    "flipped": (-1.0, 0.0, "reward sign-flipped (a control)"),
    "sac": (0.0, 1.0, "SAC on the env's own reward (the reference of what the budget allows)"),
}
CONTROLS = ("zero", "flipped")   # `--controls` without a list


def arm_name(reward_factor: float, env_factor: float = 0.0) -> str:
  """The ARMS name of (reward factor, env reward weight), else "x<F>" / "x<F>+env<G>"."""
  for name, (f, g, _) in ARMS.items():
    if (float(reward_factor), float(env_factor)) == (f, g):
      return name
  return f"x{reward_factor:g}" + (f"+env{env_factor:g}" if env_factor else "")


def arm_names(reward_factors: Optional[Sequence[float]],
              env_reward_factors: Optional[Sequence[float]] = None) -> list[str]:
  """One `arm_name` per arm of a run's factors ([] for a run without factors); a name that
  two arms share gets "#<arm index>"."""
  if reward_factors is None:
    return []
  env = env_reward_factors if env_reward_factors is not None else [0.0] * len(reward_factors)
  names = [arm_name(f, g) for f, g in zip(reward_factors, env)]
  return [f"{n}#{a}" if names.count(n) > 1 else n for a, n in enumerate(names)]


def control_arms(spec: str) -> tuple[tuple[float, ...], Optional[tuple[float, ...]]]:
  """`--controls`' value ("zero,flipped", "zero,flipped,sac", ...) as train()'s
  (reward_factors, env_reward_factors): the "swil" arm first, then the named arms in
  order; env_reward_factors None when no arm adds the env reward. ConfigError if a name
  is unknown, repeated, or "swil" (always run)."""
  names = [n.strip() for n in spec.split(",") if n.strip()]
  others = [n for n in ARMS if n != "swil"]
  bad = [n for n in names if n not in others]
  if not names or bad:
    raise ConfigError(f"--controls: unknown arm {', '.join(map(repr, bad)) or repr(spec)}; "
                      f"give a comma-separated list of {', '.join(others)} (the swil arm "
                      "always runs)")
  if len(set(names)) != len(names):
    raise ConfigError(f"--controls: an arm is named twice in {spec!r}")
  arms = [ARMS["swil"]] + [ARMS[n] for n in names]
  env = tuple(g for _, g, _ in arms)
  return tuple(f for f, _, _ in arms), (env if any(env) else None)


def split_arms(per_seed: dict[str, Any], reward_factors: Sequence[float],
               env_reward_factors: Optional[Sequence[float]], seeds: int
               ) -> dict[str, dict[str, Any]]:
  """Per-run lists (run a * seeds + j: arm a, seed j) split by arm: {arm name: {key: the
  arm's `seeds` values}} for every list of length len(reward_factors) * seeds in
  `per_seed`."""
  runs = len(reward_factors) * seeds
  return {name: {k: v[a * seeds:(a + 1) * seeds] for k, v in per_seed.items()
                 if isinstance(v, list) and len(v) == runs}
          for a, name in enumerate(arm_names(reward_factors, env_reward_factors))}


class ConfigError(ValueError):
  """A bad configuration or command line, raised before anything is compiled."""


def _opt(default: Any, help: str, *, choices: Optional[tuple] = None,
         alias: Optional[str] = None) -> Any:
  """A leaf config field with its documentation (module docstring): `help` is its meaning,
  `choices` the allowed values (one of the tuples above, checked by `validate`), `alias` a
  short flag (`--env` for env.name), also the field's name in `validate`'s messages."""
  metadata: dict[str, Any] = {"help": help}
  if choices is not None:
    metadata["choices"] = choices
  if alias is not None:
    metadata["alias"] = alias
  return dataclasses.field(default=default, metadata=metadata)


@dataclasses.dataclass(frozen=True)
class EnvConfig:
  """Which Brax env to build and how it is wrapped."""
  name: str = _opt("hopper", "Brax env (inverted_pendulum, inverted_double_pendulum, "
                   "reacher: small envs for tests; point_goal: a probe env for learning "
                   "checks, swil_jax/probe.py)", choices=ENV_NAMES, alias="env")
  backend: str = _opt("mjx", "physics backend: mjx (MuJoCo XLA), or Brax's positional "
                      "(~3x faster on CPU), generalized, spring", choices=BACKENDS,
                      alias="backend")
  episode_length: int = _opt(1000, "time limit in base-env steps; auto-reset after it (a "
                             "truncation: bootstrapped)")
  action_repeat: int = _opt(1, "base-env steps per action")


@dataclasses.dataclass(frozen=True)
class SACConfig:
  """Soft actor-critic (twin Q, target nets, automatic entropy tuning).

  Defaults follow the SWIL authors' SAC (REFERENCES.md): policy lr 3e-4, q lr
  1e-3, alpha lr tied to the q lr, gamma 0.99, tau 0.005, batch 256, actor every 2nd update.
  """
  policy_lr: float = _opt(3e-4, "actor learning rate (Adam)")
  q_lr: float = _opt(1e-3, "critic learning rate (Adam)")
  alpha_lr: Optional[float] = _opt(None, "Adam learning rate of log alpha (the entropy "
                                   "temperature); none (the default, the authors' SAC) ties "
                                   "it to sac.q_lr")
  discount: float = _opt(0.99, "gamma of the TD target")
  tau: float = _opt(0.005, "Polyak rate of the target critics")
  batch_size: int = _opt(256, "replay transitions per SAC update")
  policy_hidden: tuple[int, ...] = _opt((256, 256), "actor MLP widths")
  q_hidden: tuple[int, ...] = _opt((256, 256), "twin-Q MLP widths")
  init_alpha: float = _opt(1.0, "initial entropy temperature alpha")
  target_entropy_scale: float = _opt(1.0, "target entropy = -target_entropy_scale * "
                                     "action size")
  reward_scale: float = _opt(1.0, "multiplies the (ground-truth or imitation) reward before "
                             "the TD target")
  normalize_observations: bool = _opt(False, "running mean/std observation normalisation")
  q_layer_norm: bool = _opt(False, "LayerNorm in the critics")
  # The authors' CleanRL-lineage SAC then takes 2 actor steps at once; here it is one.
  policy_delay: int = _opt(2, "actor and temperature step on every k-th SAC update only "
                           "(the critic and the target nets on every one; TD3-style); 2 "
                           "(the default) as in the authors' SAC")


@dataclasses.dataclass(frozen=True)
class DiscConfig:
  """Projection network g = psi o phi (feature MLP phi, linear head psi, K outputs)."""
  hidden: tuple[int, ...] = _opt((128, 128), "widths of the feature MLP phi of the "
                                 "projection net / discriminator")
  activation: str = _opt("tanh", "activation of phi", choices=ACTIVATIONS)
  num_slices: int = _opt(1, "K, outputs of the linear head psi (the generalized slices); "
                         "the authors' code uses 1, the paper 10")
  learning_rate: float = _opt(3e-4, "Adam learning rate of the projection net")
  loss: str = _opt("bce", "bce (the default): every slice output is the logit of an "
                   "expert-vs-policy classifier (the paper's text, the authors' default "
                   "\"surr_loss\"); max_sw: maximise the sliced distance (a non-default "
                   "branch of the authors' code)", choices=DISC_LOSSES)
  # The authors' code labels expert 0, policy 1, which (with `bounded`) puts the policy
  # atoms above the expert's; with reward.rule "right" that orientation decides the
  # sign of the reward's bias (swil_jax/rewards/sliced_wasserstein.py: nearest_atom).
  expert_label: int = _opt(0, "bce: the label of expert samples (policy samples get 1 - it); "
                           "0 (the default) as in the authors' code", choices=EXPERT_LABELS)
  bounded: bool = _opt(True, "a tanh after the head psi: projections in [-1, 1] (the "
                       "default, the authors' code); SWIL's projection net only: the "
                       "baselines' discriminators are never bounded")
  update_every: int = _opt(100, "env steps between projection-net updates (and atom "
                           "refreshes)")
  batch_size: int = _opt(256, "replay and expert samples per projection-net update")
  spectral_norm: bool = _opt(False, "spectral normalisation of every layer")
  gradient_penalty: float = _opt(0.0, "coefficient of (|grad g| - 1)^2 at interpolates "
                                 "(0: none)")


@dataclasses.dataclass(frozen=True)
class RewardConfig:
  """The sliced-Wasserstein atom-replacement reward."""
  space: str = _opt("sa", "measurable space X: s (state), sa (state, action), ss (state, "
                    "next state), sas, sas_absorbing (sas plus the termination flag as a "
                    "feature; the TD target still stops at termination: see "
                    "reward.absorbing)", choices=SPACES)
  num_atoms: int = _opt(256, "n, sorted atoms per slice (policy and expert)")
  num_cached: int = _opt(1, "Q, projection snapshots averaged in the reward (paper 3.4)")
  replace_atoms: bool = _opt(False, "replace nearest atoms with fresh samples when that "
                             "lowers W2 (paper 3.4, replacing atoms)")
  scale: float = _opt(1.0, "multiplies the SWIL reward")
  rule: str = _opt("right", "which policy atom a sample replaces: right (the default): the "
                   "first atom >= the sample (the authors' default \"diff\"; "
                   "rewards/sliced_wasserstein.py: nearest_atom), or nearest (the paper)",
                   choices=REWARD_RULES)
  form: str = _opt("replacement", "replacement: minus the change of W2^2 when the sample "
                   "replaces its atom (eq. 5); transport: minus the sample's squared distance "
                   "to the matched expert quantile (smooth in x; the authors' non-default "
                   "branch); potential: minus the Kantorovich potential of W2^2 (its first "
                   "variation in the policy measure), shifted to 0 at the worst policy atom, "
                   "so >= 0 on the policy's support (rewards/sliced_wasserstein.py: FORMS)",
                   choices=REWARD_FORMS)
  atom_weight: str = _opt("unit", "weight of one atom in the reward: unit (per-slice term "
                          "(x-e)^2 - (a-e)^2) or 1/n (divided by n: the exact change of "
                          "SW2^2; the authors' default)", choices=ATOM_WEIGHTS)
  relabel: bool = _opt(False, "true: SAC batches are relabelled with the current atoms at "
                       "sample time; false (the default, the authors' code): the reward is "
                       "computed once, when a transition is collected (with that moment's "
                       "atoms), and stored in the replay buffer")
  absorbing: bool = _opt(False, "DAC's absorbing states (swil_jax/rewards/spaces.py): a terminal "
                         "transition leads to an absorbing self-loop with its own SWIL reward "
                         "r_abs, whose discounted tail gamma / (1 - gamma) * r_abs is added "
                         "to the terminal step's reward; policy and expert measures hold one "
                         "absorbing sample per termination; false: the TD target stops at "
                         "termination (reward 0 afterwards)")
  # The SWIL reward averages ~0 while SAC's entropy term alpha * H turns negative at the
  # default target entropy (-|A|), so with fall terminations ending an episode early can
  # pay. A lever to test, not a fix: on hopper (CPU, 150k steps, 1 seed each,
  # experiments/results/diag/README.md) all of 0, 0.05, 0.2 dipped to ~230 mid-run and
  # ended at 257, 2111, 1074: too noisy to pick a default.
  offset: float = _opt(0.0, "added to every SWIL reward (after reward.scale), per env step: "
                       "> 0 is a survival bonus")
  standardize: bool = _opt(False, "measure each slice in units of its (pooled policy + "
                           "expert) atom std, so the reward does not grow with the projection "
                           "net's weights (the max-SW loss is unbounded); off by default, as "
                           "in the authors' code")


@dataclasses.dataclass(frozen=True)
class BaselineConfig:
  """The baselines' settings (GAIL, GAIL-SN, DAC, AIRL, PWIL); defaults follow the papers.

  Read from `cfg.baselines` when the TrainConfig has such a field, else these defaults.
  """
  dac_gradient_penalty: float = _opt(10.0, "DAC's coefficient on (|grad_x logit| - 1)^2 "
                                     "(target norm 1)")
  dac_entropy_coef: float = _opt(1e-3, "DAC's bonus on the mean Bernoulli entropy of D "
                                 "(loss -= coef * H)")
  dac_reward: str = _opt("logit", "DAC's reward: logit (log D - log(1-D), the DAC code's "
                         "default) or softplus (-log(1-D), GAIL's)", choices=DAC_REWARDS)
  gail_entropy_coef: float = _opt(0.0, "entropy bonus of GAIL, GAIL-SN and AIRL (0: none)")
  reward_clip: float = _opt(0.0, "if > 0, every adversarial reward is clipped to [-clip, "
                            "clip] (for DAC, r(x) and r(x_abs) before the absorbing tail is "
                            "added); 0: off")
  pwil_alpha: float = _opt(5.0, "PWIL's reward scale alpha")
  pwil_beta: float = _opt(5.0, "PWIL's beta in exp(-beta * T / sqrt(d) * cost)")


@dataclasses.dataclass(frozen=True)
class BCConfig:
  """Behaviour cloning settings (read from `cfg.bc` when the TrainConfig has it)."""
  num_steps: int = _opt(10_000, "gradient steps of a --algo bc run")
  steps_per_chunk: int = _opt(1_000, "gradient steps per trainer chunk (one metrics line "
                              "each)")
  batch_size: int = _opt(256, "demo transitions per step (sampled with replacement)")
  learning_rate: float = _opt(1e-3, "Adam learning rate")
  loss: str = _opt("mse", "mse: squared error of the deterministic action tanh(mean(s)); "
                   "nll: negative log-likelihood of the tanh-Gaussian (swil_jax/learners/bc.py)",
                   choices=BC_LOSSES)
  fit_normalizer: bool = _opt(True, "feed the demo observations to an enabled SAC "
                              "observation normaliser first")


@dataclasses.dataclass(frozen=True)
class PPOConfig:
  """PPO settings (read from `cfg.ppo` when the TrainConfig has it).

  The env count is `cfg.num_envs` and the budget `cfg.total_steps`; defaults here are
  SB3/Brax-style continuous-control settings for a 1M-step budget (use ~64 envs).
  """
  unroll_length: int = _opt(32, "steps per env per PPO rollout")
  num_minibatches: int = _opt(8, "minibatches per epoch")
  num_epochs: int = _opt(10, "epochs over each rollout")
  discount: float = _opt(0.99, "gamma")
  gae_lambda: float = _opt(0.95, "GAE lambda")
  clip_eps: float = _opt(0.2, "clip range of the probability ratio")
  entropy_coef: float = _opt(1e-3, "entropy bonus coefficient")
  value_coef: float = _opt(0.5, "value loss weight")
  learning_rate: float = _opt(3e-4, "Adam learning rate")
  max_grad_norm: float = _opt(0.5, "clip of the global gradient norm")
  value_hidden: tuple[int, ...] = _opt((256, 256), "value MLP widths")
  reward_scale: float = _opt(1.0, "multiplies the (imitation) reward")
  normalize_advantages: bool = _opt(True, "per-minibatch advantage normalisation")
  normalize_observations: bool = _opt(True, "running mean/std observation normalisation "
                                      "(the SAC state's normaliser, also applied by the saved "
                                      "policy); overrides sac.normalize_observations for PPO")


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
  algo: str = _opt("swil", _algo_help(), choices=ALGORITHMS)
  demos: Optional[str] = _opt(None, "demo directory; none: data/<env>")
  num_demos: int = _opt(1, "demo trajectories used: the first n of the demo file")
  subsample: int = _opt(1, "keep every k-th demo transition (random offset per trajectory)")
  num_envs: int = _opt(1, "parallel envs")
  total_steps: int = _opt(1_000_000, "env steps (all envs together), prefill included")
  utd_ratio: float = _opt(1.0, "SAC gradient updates per env step")
  learning_starts: int = _opt(5000, "env steps of uniform random actions before learning "
                              "(the prefill)")
  buffer_size: int = _opt(1_000_000, "replay capacity (FIFO)")
  eval_every: int = _opt(50_000, "env steps between evaluations (deterministic policy, "
                         "ground-truth reward)")
  eval_episodes: int = _opt(10, "episodes per evaluation and seed")
  log_every: int = _opt(10_000, "env steps per compiled chunk / metrics line")
  checkpoint_every: int = _opt(100_000, "env steps between checkpoints (0: none, not even the "
                               "final one; no --resume)")
  keep_checkpoints: int = _opt(3, "checkpoints kept (the newest)")
  seed: int = _opt(0, "seed of the first vmapped seed (seed i of --seeds N is seed + i)")
  # Device layout: swil_jax/sharding.py.
  shard_seeds: bool = _opt(True, "split the seed axis over all devices when seeds % devices "
                           "== 0 (else one device)")
  shard_envs: bool = _opt(False, "split one seed's envs, replay and SAC batch over the "
                          "devices, with pmean-averaged gradients")


# ----------------------------------------------------------------------------- presets

PRESETS: dict[str, dict[str, Any]] = {
    # GPU presets: the defaults (1M steps, UTD 1, batch 256, disc every 100 env steps, SxA;
    # the SWIL settings of "authors" with unit atom weights) with 128 parallel envs on MJX.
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
    # SWIL with the max-SW discriminator loss on 10 unbounded slices, the nearest rule,
    # standardized slices, SAC batches relabelled with the current atoms, alpha lr 3e-4, no
    # policy delay: the configuration of the probe learning checks
    # (tests/test_learning_check.py) and of the ablation's max-sw rows; on hopper it
    # imitates less reliably than the defaults (README, "Does it imitate?").
    "max-sw": {"disc": {"loss": "max_sw", "expert_label": 1, "bounded": False,
                              "num_slices": 10},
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
  return max((_field(cfg, f) for f in algorithm(algo).update_batch_fields), default=0)


def update_batch_formula(algo: str) -> str:
  """How `update_batch_size(algo, .)` reads the config, for messages."""
  fields = algorithm(algo).update_batch_fields
  return fields[0] if len(fields) == 1 else f"max({', '.join(fields)})"


def _positive_ints(section: str, obj: Any, names: Sequence[str]) -> None:
  for name in names:
    v = getattr(obj, name)
    if not (isinstance(v, int) and not isinstance(v, bool) and v >= 1):
      raise ConfigError(f"{section}.{name} must be a positive integer, got {v!r}")


def _numbers(section: str, obj: Any, names: Sequence[str], *, low: float, strict: bool,
             what: str) -> None:
  for name in names:
    v = getattr(obj, name)
    if not (math.isfinite(v) and (v > low if strict else v >= low)):
      raise ConfigError(f"{section}.{name} must be {what}, got {v!r}")


def check_ppo(p: "PPOConfig") -> None:
  """The ppo section's numbers (ConfigError naming the field); part of `validate`."""
  _positive_ints("ppo", p, ("unroll_length", "num_minibatches", "num_epochs"))
  for name in ("discount", "gae_lambda"):
    v = getattr(p, name)
    if not 0.0 <= v <= 1.0:
      raise ConfigError(f"ppo.{name} must be in [0, 1], got {v!r}")
  _numbers("ppo", p, ("clip_eps", "learning_rate", "max_grad_norm"), low=0.0, strict=True,
           what="a positive number")
  _numbers("ppo", p, ("entropy_coef", "value_coef"), low=0.0, strict=False,
           what="a number >= 0")
  if not all(h >= 1 for h in p.value_hidden):
    raise ConfigError(f"ppo.value_hidden sizes must be positive, got {p.value_hidden}")


def check_bc(b: "BCConfig") -> None:
  """The bc section's numbers and loss (ConfigError naming the field); part of `validate`."""
  _positive_ints("bc", b, ("num_steps", "steps_per_chunk", "batch_size"))
  _numbers("bc", b, ("learning_rate",), low=0.0, strict=True, what="a positive number")
  if b.loss not in BC_LOSSES:
    raise ConfigError(f"bc.loss must be one of {', '.join(BC_LOSSES)}, got {b.loss!r}")


def check_baselines(b: "BaselineConfig") -> None:
  """The baselines section (ConfigError naming the field); part of `validate`."""
  _numbers("baselines", b, ("dac_gradient_penalty", "dac_entropy_coef", "gail_entropy_coef",
                            "reward_clip"), low=0.0, strict=False,
           what="a finite number >= 0")
  _numbers("baselines", b, ("pwil_alpha", "pwil_beta"), low=0.0, strict=True,
           what="a positive number")
  if b.dac_reward not in DAC_REWARDS:
    raise ConfigError(f"baselines.dac_reward must be one of {', '.join(DAC_REWARDS)}, "
                      f"got {b.dac_reward!r}")



def validate(cfg: TrainConfig, *, seeds: int = 1) -> None:
  """Checks a config without compiling anything. Raises ConfigError naming the field.

  The rules that need the devices (shard_envs: sizes that split evenly) live in
  `swil_jax.sharding.plan`; `swil_jax.train.validate` runs both.
  """
  def need(ok: bool, msg: str):
    if not ok:
      raise ConfigError(msg)

  for leaf in leaf_fields(cfg):   # every field with "choices" in its metadata
    choices = leaf.field.metadata.get("choices")
    if choices is not None and leaf.value not in choices:
      raise ConfigError(choice_error(leaf.field.metadata.get("alias", leaf.name), leaf.value,
                                     choices))
  check_ppo(cfg.ppo)
  check_bc(cfg.bc)
  check_baselines(cfg.baselines)
  need(not cfg.reward.absorbing or cfg.sac.discount < 1.0,
       f"reward.absorbing needs sac.discount < 1 (the absorbing tail is r_abs / (1 - gamma)), "
       f"got {cfg.sac.discount}")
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
  if ALGORITHM_TABLE[cfg.algo].learner != "offpolicy":
    return  # no replay buffer / prefill; their learners validate their own settings
  need(cfg.buffer_size <= 2**31 - 1,
       f"buffer_size ({cfg.buffer_size}) must be at most 2**31 - 1: replay slots are int32")
  need(cfg.buffer_size >= cfg.num_envs,
       f"buffer_size ({cfg.buffer_size}) must hold one step of all envs (num_envs={cfg.num_envs})")
  prefill = math.ceil(cfg.learning_starts / cfg.num_envs) * cfg.num_envs
  need(cfg.sac.batch_size <= cfg.buffer_size,
       f"sac.batch_size ({cfg.sac.batch_size}) is larger than buffer_size ({cfg.buffer_size})")
  update_batch = update_batch_size(cfg.algo, cfg)
  need(max(cfg.sac.batch_size, update_batch) <= max(prefill, 1),
       f"learning_starts ({cfg.learning_starts}) must fill at least one batch: "
       + ", ".join(f"{f}={_field(cfg, f)}"
                   for f in ("sac.batch_size",) + ALGORITHM_TABLE[cfg.algo].update_batch_fields))
  need(cfg.total_steps > prefill,
       f"total_steps ({cfg.total_steps}) must exceed the prefill of learning_starts ({prefill})")
  need(update_batch <= cfg.buffer_size,
       f"the imitation update batch {update_batch_formula(cfg.algo)} = {update_batch} "
       f"is larger than buffer_size ({cfg.buffer_size})")
  need(math.isfinite(cfg.reward.scale), f"reward.scale must be finite, got {cfg.reward.scale!r}")
  need(math.isfinite(cfg.sac.target_entropy_scale),
       f"sac.target_entropy_scale must be finite, got {cfg.sac.target_entropy_scale!r}")


# ----------------------------------------------------------------------------- documentation

class Leaf(NamedTuple):
  """One leaf field of a config: its dotted name (the flag without "--"), the dataclass
  field (its metadata: help, choices, alias), its value and its type hint."""
  name: str
  field: dataclasses.Field
  value: Any
  hint: Any


def leaf_fields(cfg: Any, prefix: str = "") -> list[Leaf]:
  """The leaf fields of a config instance, nested ones first-in-place (definition order)."""
  hints = typing.get_type_hints(type(cfg))
  out = []
  for f in dataclasses.fields(cfg):
    value = getattr(cfg, f.name)
    if dataclasses.is_dataclass(value):
      out.extend(leaf_fields(value, prefix + f.name + "."))
    else:
      out.append(Leaf(prefix + f.name, f, value, hints[f.name]))
  return out


def choice_error(label: str, value: Any, choices: tuple) -> str:
  """`validate`'s message for a value outside a field's choices (one line)."""
  if all(isinstance(c, str) for c in choices):
    return f"unknown {label} {value!r}; valid: {', '.join(choices)}"
  return f"{label} must be {' or '.join(map(str, choices))}, got {value!r}"


def _optional_of(hint: Any) -> Any:
  """X for Optional[X], else None."""
  if typing.get_origin(hint) in (typing.Union, getattr(_types, "UnionType", None)):
    return next(a for a in typing.get_args(hint) if a is not type(None))
  return None


def cli_text(value: Any) -> str:
  """A value as it is written on the command line (what `_coerce` reads back)."""
  if value is None:
    return "none"
  if isinstance(value, bool):
    return "true" if value else "false"
  if isinstance(value, tuple):
    return ",".join(map(str, value))
  return str(value)


class FlagDoc(NamedTuple):
  """The documentation of one config flag, as `--help` and README's table show it."""
  name: str                  # dotted field name; the flag is "--" + name
  alias: Optional[str]       # a short flag for the same field ("env": --env), or None
  kind: str                  # "int", "float", "str", "bool", "ints" (a tuple), "float|none"...
  default: str               # the default as written on the command line (cli_text)
  help: str                  # the field's meaning
  choices: Optional[tuple]   # the allowed values (the tuple `validate` checks), or None

  @property
  def values(self) -> str:
    """The allowed values in words."""
    if self.choices is not None:
      return ", ".join(map(str, self.choices))
    base, _, optional = self.kind.partition("|")
    words = {"int": "int", "float": "float", "str": "string", "bool": "true, false",
             "ints": "ints, comma-separated"}[base]
    return words + (" or none" if optional else "")


def _kind(hint: Any) -> str:
  inner = _optional_of(hint)
  if inner is not None:
    return _kind(inner) + "|none"
  if typing.get_origin(hint) is tuple:
    return typing.get_args(hint)[0].__name__ + "s"
  return hint.__name__


def flag_docs() -> list[FlagDoc]:
  """Every config field's documentation, in TrainConfig's order: the one source of `--help`
  (swil_jax/train.py) and of README's config table (`markdown_table`)."""
  return [FlagDoc(leaf.name, leaf.field.metadata.get("alias"), _kind(leaf.hint),
                  cli_text(leaf.value), leaf.field.metadata["help"],
                  leaf.field.metadata.get("choices"))
          for leaf in leaf_fields(TrainConfig())]


README_START = "<!-- config-table:start -->"
README_END = "<!-- config-table:end -->"
README_COMMAND = "python -m swil_jax.config --readme README.md"


def markdown_table() -> str:
  """README's config table, between README_START and README_END (exclusive)."""
  def cell(text: str) -> str:
    return text.replace("|", "\\|")

  def code_list(text: str) -> str:
    return ", ".join(f"`{v}`" for v in text.split(", "))

  lines = [f"<!-- generated from swil_jax/config.py by `{README_COMMAND}`; "
           "do not edit by hand -->",
           "| flag | values | default | meaning |", "|---|---|---|---|"]
  for d in flag_docs():
    flag = f"`--{d.name}`" + (f" (`--{d.alias}`)" if d.alias else "")
    values = code_list(d.values) if d.choices is not None or d.kind == "bool" else d.values
    lines.append(f"| {flag} | {cell(values)} | `{cell(d.default)}` | {cell(d.help)} |")
  return "\n".join(lines) + "\n"


def readme_with_table(text: str) -> str:
  """`text` (README.md) with the part between its config-table markers regenerated."""
  start, end = text.find(README_START), text.find(README_END)
  if start < 0 or end < start:
    raise ConfigError(f"README has no {README_START} ... {README_END} markers")
  head = text[:start + len(README_START)]
  return head + "\n" + markdown_table() + text[end:]


def main(argv: Optional[list[str]] = None) -> int:
  import argparse
  p = argparse.ArgumentParser(prog="python -m swil_jax.config",
                              description="The config documentation, generated from the "
                                          "field metadata in swil_jax/config.py.")
  g = p.add_mutually_exclusive_group(required=True)
  g.add_argument("--markdown", action="store_true", help="print README's config table")
  g.add_argument("--readme", metavar="PATH",
                 help="rewrite the config table of PATH (README.md) between its markers")
  ns = p.parse_args(argv)
  if ns.markdown:
    print(markdown_table(), end="")
    return 0
  with open(ns.readme) as f:
    text = f.read()
  try:
    new = readme_with_table(text)
  except ConfigError as e:
    p.exit(2, f"error: {ns.readme}: {e}\n")
  if new != text:
    with open(ns.readme, "w") as f:
      f.write(new)
  print(f"{ns.readme}: config table {'updated' if new != text else 'already current'}")
  return 0


if __name__ == "__main__":
  import sys
  sys.exit(main())

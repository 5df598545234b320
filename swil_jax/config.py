"""The config schema: frozen dataclasses, their allowed values, reading a config from a dict.

Everything that fixes a shape or a loop length lives here and is closed over by
`make_train`, so it is static under `jax.jit`. Derived values are properties.

Every leaf field carries its rules and documentation in `dataclasses.field(metadata=...)`
(see `_opt`): "help" (its meaning), "choices" (the allowed values: the very tuples below,
or the names of the dict ALGORITHMS),
the bounds "minimum", "exclusive_minimum", "maximum" and "finite", and "alias" (a short
flag). `validation.validate` checks every field's choices and bounds from this metadata in
one loop; the CLI's `--help` (swil_jax/cli.py) and README's config table (`python -m
swil_jax.configdocs --readme README.md`) are both generated from it by
`configdocs.flag_docs`. The presets, and `presets.resolve` (how the CLI, train() and the
experiments put a run's config together), are swil_jax/presets.py.

This is the bottom layer (docs/architecture.md): it imports nothing of swil_jax, so
every other module may raise `ConfigError` and read the allowed-value lists below.
"""
import dataclasses
import types as _types
import typing
from typing import Any, Collection, NamedTuple, Optional, Sequence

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
POLICY_STDS = ("log_range", "softplus")   # swil_jax/sac.py: log_std_from_raw
PREFILL_ACTIONS = ("uniform", "policy")   # swil_jax/learners/offpolicy.py: make_train's init
BC_LOSSES = ("mse", "nll")                # swil_jax/learners/bc.py

# The algorithms (`--algo NAME`) with their one-line meaning in `--help` and README's
# config table, sorted by name: the names and docs of the algorithm table, whose rows (each
# name's reward factory and learner, as objects) are swil_jax/algorithms.py's TABLE. They
# live here, in the bottom layer, so that the config schema, validation and the docs need
# no reward or learner module; algorithms.py refuses to import when its names differ.
ALGORITHMS: dict[str, str] = {
    "airl": "AIRL on SAC",
    "bc": "behaviour cloning of the demos: no env steps but its evaluations",
    "dac": "DAC on SAC: absorbing states, gradient penalty",
    "gail": "GAIL on SAC",
    "gail-ppo": "GAIL on PPO, spectrally normalised discriminator",
    "gail-sn": "GAIL on SAC, spectrally normalised discriminator",
    "pwil": "PWIL on SAC: a greedy Wasserstein coupling to the demos",
    "sac": "SAC on the env's own reward: no imitation",
    "swil": "this paper: the sliced-Wasserstein reward, on SAC",
}


def _algo_help() -> str:
  return "the algorithm: " + "; ".join(f"{n} ({h})" for n, h in ALGORITHMS.items())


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
  arm's `seeds` values}} for every "*_per_seed" list of `per_seed` (None values, e.g. no
  normalized return, are left out). Only those keys, whatever the seed count: a list that
  merely has len(reward_factors) * seeds entries (reward_factors itself at seeds=1) is
  not split. ValueError for a "*_per_seed" list of another length."""
  runs = len(reward_factors) * seeds
  lists = {k: v for k, v in per_seed.items() if k.endswith("_per_seed") and isinstance(v, list)}
  bad = [f"{k} ({len(v)})" for k, v in lists.items() if len(v) != runs]
  if bad:
    raise ValueError(f"split_arms: {', '.join(bad)} should hold one value per run "
                     f"({len(reward_factors)} arms x {seeds} seeds = {runs})")
  return {name: {k: v[a * seeds:(a + 1) * seeds] for k, v in lists.items()}
          for a, name in enumerate(arm_names(reward_factors, env_reward_factors))}


def arm_means(per_run: Sequence[float], reward_factors: Sequence[float],
              env_reward_factors: Optional[Sequence[float]], seeds: int) -> dict[str, float]:
  """{arm name: the mean of its `seeds` values} of one value per run (run a * seeds + j:
  arm a, seed j), e.g. each arm's eval return for the progress bar."""
  split = split_arms({"value_per_seed": [float(v) for v in per_run]}, reward_factors,
                     env_reward_factors, seeds)
  return {name: sum(arm["value_per_seed"]) / seeds for name, arm in split.items()}


class ConfigError(ValueError):
  """A bad configuration or command line, raised before anything is compiled."""


def _opt(default: Any, help: str, *, choices: Optional[Collection] = None,
         alias: Optional[str] = None, minimum: Optional[float] = None,
         exclusive_minimum: Optional[float] = None, maximum: Optional[float] = None,
         finite: bool = False) -> Any:
  """A leaf config field with its rules and documentation (module docstring): `help` is its
  meaning, `choices` the allowed values (one of the tuples above), `alias` a short flag
  (`--env` for env.name), also the field's name in `validate`'s messages.

  Bounds (`validation.validate` checks them, `configdocs` shows them): the value must be
  >= `minimum`, > `exclusive_minimum` and <= `maximum`; a float field with a bound, or
  with `finite`, must be finite. An int field with bounds must be an int (not a bool); a
  tuple field's bounds hold for each of its entries; a None value (an Optional field) is
  not checked.
  """
  metadata: dict[str, Any] = {"help": help}
  for key, value in (("choices", choices), ("alias", alias), ("minimum", minimum),
                     ("exclusive_minimum", exclusive_minimum), ("maximum", maximum)):
    if value is not None:
      metadata[key] = value
  if finite:
    metadata["finite"] = True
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
                             "truncation: bootstrapped)", minimum=1)
  action_repeat: int = _opt(1, "base-env steps per action", minimum=1)


@dataclasses.dataclass(frozen=True)
class SACConfig:
  """Soft actor-critic (twin Q, target nets, automatic entropy tuning).

  Defaults follow the SWIL authors' SAC (docs/references.md): policy lr 3e-4, q lr
  1e-3, alpha lr tied to the q lr, gamma 0.99, tau 0.005, batch 256, actor every 2nd update.
  """
  policy_lr: float = _opt(3e-4, "actor learning rate (Adam)", exclusive_minimum=0.0)
  q_lr: float = _opt(1e-3, "critic learning rate (Adam)", exclusive_minimum=0.0)
  alpha_lr: Optional[float] = _opt(None, "Adam learning rate of log alpha (the entropy "
                                   "temperature); none (the default, the authors' SAC) ties "
                                   "it to sac.q_lr", exclusive_minimum=0.0)
  discount: float = _opt(0.99, "gamma of the TD target", minimum=0.0, maximum=1.0)
  tau: float = _opt(0.005, "Polyak rate of the target critics", exclusive_minimum=0.0,
                    maximum=1.0)
  batch_size: int = _opt(256, "replay transitions per SAC update", minimum=1)
  policy_hidden: tuple[int, ...] = _opt((256, 256), "actor MLP widths", minimum=1)
  q_hidden: tuple[int, ...] = _opt((256, 256), "twin-Q MLP widths", minimum=1)
  init_alpha: float = _opt(1.0, "initial entropy temperature alpha", exclusive_minimum=0.0)
  learn_alpha: bool = _opt(True, "tune alpha toward the target entropy (the default); false "
                           "keeps it at sac.init_alpha for the whole run (a fixed "
                           "temperature, as in the first SAC)")
  target_entropy_scale: float = _opt(1.0, "target entropy = -target_entropy_scale * "
                                     "action size", finite=True)
  normalize_observations: bool = _opt(False, "running mean/std observation normalisation")
  q_layer_norm: bool = _opt(False, "LayerNorm in the critics")
  # The authors' CleanRL-lineage SAC then takes 2 actor steps at once; here it is one.
  policy_delay: int = _opt(2, "actor and temperature step on every k-th SAC update only "
                           "(the critic and the target nets on every one; TD3-style); 2 "
                           "(the default) as in the authors' SAC", minimum=1)
  policy_std: str = _opt("log_range", "the pre-tanh Gaussian's std from the actor's raw "
                         "output: log_range (the default, the authors' and CleanRL's SAC) "
                         "squashes log std into [-5, 2] by a tanh (std 0.22 at raw 0); "
                         "softplus (Brax's SAC) takes softplus(raw) + 0.001 (0.69 at raw 0)",
                         choices=POLICY_STDS)


@dataclasses.dataclass(frozen=True)
class DiscConfig:
  """Projection network g = psi o phi (feature MLP phi, linear head psi, K outputs)."""
  hidden: tuple[int, ...] = _opt((128, 128), "widths of the feature MLP phi of the "
                                 "projection net / discriminator", minimum=1)
  activation: str = _opt("tanh", "activation of phi", choices=ACTIVATIONS)
  num_slices: int = _opt(1, "K, outputs of the linear head psi (the generalized slices); "
                         "the authors' code uses 1, the paper 10", minimum=1)
  learning_rate: float = _opt(3e-4, "Adam learning rate of the projection net",
                              exclusive_minimum=0.0)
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
                           "refreshes)", minimum=1)
  batch_size: int = _opt(256, "replay and expert samples per projection-net update",
                         minimum=1)
  spectral_norm: bool = _opt(True, "spectral normalisation of every layer of SWIL's projection "
                             "net (the default; the authors' code has none: presets 'authors', "
                             "'probe' and 'max-sw' turn it off); the baselines set their own")
  gradient_penalty: float = _opt(0.0, "coefficient of (|grad g| - 1)^2 at interpolates "
                                 "(0: none)", minimum=0.0)
  # With `bounded` the BCE logits lie in [-1, 1], where the loss still has slope
  # sigmoid(1) - 1 = -0.27 at the bound: every update pushes psi's pre-tanh output further
  # out, until g puts (nearly) every replay sample at one end and the reward stops varying
  # with x. Targets smoothed to 1 - eps/2 and eps/2 put the loss's minimum at the logit
  # log((2 - eps) / eps), inside (-1, 1) for eps > 0.54 (docs/imitation_check.md).
  label_smoothing: float = _opt(0.0, "bce: the classifier's targets are 1 - eps/2 and eps/2 "
                                "instead of 1 and 0 (0: none, the authors'); SWIL's projection "
                                "net only", minimum=0.0, maximum=0.9)


@dataclasses.dataclass(frozen=True)
class RewardConfig:
  """The sliced-Wasserstein atom-replacement reward; `scale` and `offset` shape every
  algorithm's reward (swil_jax/rewards/shaping.py)."""
  space: str = _opt("sa", "measurable space X: s (state), sa (state, action), ss (state, "
                    "next state), sas, sas_absorbing (sas plus the termination flag as a "
                    "feature; the TD target still stops at termination: see "
                    "reward.absorbing)", choices=SPACES)
  num_atoms: int = _opt(256, "n, sorted atoms per slice (policy and expert)", minimum=1)
  num_cached: int = _opt(1, "Q, projection snapshots averaged in the reward (paper 3.4)",
                         minimum=1)
  replace_atoms: bool = _opt(False, "replace nearest atoms with fresh samples when that "
                             "lowers W2 (paper 3.4, replacing atoms)")
  scale: float = _opt(1.0, "multiplies the reward the learner sees, every algorithm's (SWIL's, "
                      "a discriminator's, PWIL's, the env's for algo sac), before reward.offset "
                      "and the arm factors: the one reward scale (swil_jax/rewards/shaping.py)",
                      finite=True)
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
  relabel: bool = _opt(True, "true (the default): SAC batches are relabelled with the current "
                       "atoms at sample time; false (the authors' code, preset 'authors'): the "
                       "reward is computed once, when a transition is collected (with that "
                       "moment's atoms), and stored in the replay buffer")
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
  offset: float = _opt(0.0, "added to the reward the learner sees after reward.scale, per "
                       "env step (> 0 is a survival bonus); the arm factors multiply both "
                       "(swil_jax/rewards/shaping.py)", finite=True)
  normalize_features: bool = _opt(False, "standardize every feature of X by the demos' own "
                                  "mean and std (fixed at init; a feature the demos hold "
                                  "constant keeps unit scale) before the projection net, so "
                                  "its first layer sees inputs of unit scale whatever the "
                                  "env's units (halfcheetah's demo velocities reach 27, "
                                  "humanoid's features 118); an affine change of the net's "
                                  "input, the same function class")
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
                                     "(target norm 1)", minimum=0.0)
  dac_entropy_coef: float = _opt(1e-3, "DAC's bonus on the mean Bernoulli entropy of D "
                                 "(loss -= coef * H)", minimum=0.0)
  dac_reward: str = _opt("logit", "DAC's reward: logit (log D - log(1-D), the DAC code's "
                         "default) or softplus (-log(1-D), GAIL's)", choices=DAC_REWARDS)
  gail_entropy_coef: float = _opt(0.0, "entropy bonus of GAIL, GAIL-SN and AIRL (0: none)",
                                  minimum=0.0)
  reward_clip: float = _opt(0.0, "if > 0, every adversarial reward is clipped to [-clip, "
                            "clip] (for DAC, r(x) and r(x_abs) before the absorbing tail is "
                            "added); 0: off", minimum=0.0)
  pwil_alpha: float = _opt(5.0, "PWIL's reward scale alpha", exclusive_minimum=0.0)
  pwil_beta: float = _opt(5.0, "PWIL's beta in exp(-beta * T / sqrt(d) * cost)",
                          exclusive_minimum=0.0)


@dataclasses.dataclass(frozen=True)
class BCConfig:
  """Behaviour cloning settings (read from `cfg.bc` when the TrainConfig has it)."""
  num_steps: int = _opt(10_000, "gradient steps of a --algo bc run", minimum=1)
  steps_per_chunk: int = _opt(1_000, "gradient steps per trainer chunk (one metrics line "
                              "each)", minimum=1)
  batch_size: int = _opt(256, "demo transitions per step (sampled with replacement)",
                         minimum=1)
  learning_rate: float = _opt(1e-3, "Adam learning rate", exclusive_minimum=0.0)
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
  unroll_length: int = _opt(32, "steps per env per PPO rollout", minimum=1)
  num_minibatches: int = _opt(8, "minibatches per epoch", minimum=1)
  num_epochs: int = _opt(10, "epochs over each rollout", minimum=1)
  discount: float = _opt(0.99, "gamma", minimum=0.0, maximum=1.0)
  gae_lambda: float = _opt(0.95, "GAE lambda", minimum=0.0, maximum=1.0)
  clip_eps: float = _opt(0.2, "clip range of the probability ratio", exclusive_minimum=0.0)
  entropy_coef: float = _opt(1e-3, "entropy bonus coefficient", minimum=0.0)
  value_coef: float = _opt(0.5, "value loss weight", minimum=0.0)
  learning_rate: float = _opt(3e-4, "Adam learning rate", exclusive_minimum=0.0)
  max_grad_norm: float = _opt(0.5, "clip of the global gradient norm",
                              exclusive_minimum=0.0)
  value_hidden: tuple[int, ...] = _opt((256, 256), "value MLP widths", minimum=1)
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
  num_demos: int = _opt(1, "demo trajectories used: the first n of the demo file", minimum=1)
  subsample: int = _opt(1, "keep every k-th demo transition (random offset per trajectory)",
                        minimum=1)
  # None: the env preset's value (swil_jax/presets.py: ENV_PRESETS), filled in by
  # presets.with_env_defaults, which train() runs first.
  num_envs: Optional[int] = _opt(None, "parallel envs; none: the env's own (128 for ant, "
                                 "halfcheetah, hopper, walker2d; 16 for humanoid; 1 for "
                                 "the others)", minimum=1)
  total_steps: int = _opt(1_000_000, "env steps (all envs together), prefill included",
                          minimum=1)
  utd_ratio: float = _opt(1.0, "SAC gradient updates per env step", exclusive_minimum=0.0)
  learning_starts: int = _opt(5000, "env steps of the prefill (prefill_actions) before "
                              "learning", minimum=0)
  prefill_actions: str = _opt("uniform", "the prefill's actions: uniform (the default, the "
                              "authors' and CleanRL's SAC) in [-1, 1]^A, or policy: the "
                              "initial SAC policy's samples (Brax's SAC); a learner without "
                              "replay (gail-ppo, bc) takes the default only",
                              choices=PREFILL_ACTIONS)
  buffer_size: int = _opt(1_000_000, "replay capacity (FIFO)", minimum=1)
  eval_every: int = _opt(50_000, "env steps between evaluations (deterministic policy, "
                         "ground-truth reward)", minimum=1)
  eval_episodes: int = _opt(10, "episodes per evaluation and seed", minimum=1)
  log_every: int = _opt(10_000, "env steps per compiled chunk / metrics line", minimum=1)
  checkpoint_every: int = _opt(100_000, "env steps between checkpoints (0: none, not even the "
                               "final one; no --resume)", minimum=0)
  keep_checkpoints: int = _opt(3, "checkpoints kept (the newest)", minimum=1)
  seed: int = _opt(0, "seed of the first vmapped seed (seed i of --seeds N is seed + i)")
  # Device layout: swil_jax/sharding.py.
  shard_seeds: bool = _opt(True, "split the seed axis over all devices when seeds % devices "
                           "== 0 (else one device)")
  shard_envs: bool = _opt(False, "split one seed's envs, replay and SAC batch over the "
                          "devices, with pmean-averaged gradients")


def with_reward_factor(cfg: "TrainConfig", factor: float) -> "TrainConfig":
  """cfg with reward.scale and reward.offset multiplied by `factor`: the config of arm
  `factor` run on its own (0: reward zeroed, -1: sign-flipped), the run that
  train(cfg, reward_factors=[factor]) is (rewards/shaping.py: F x (scale x r + offset)),
  bitwise for factors 1, 0 and -1."""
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


# Keys that config.json files written before their removal hold, and what replaced them.
# Each held the identity 1.0 by default: that value is dropped (the run is the same run);
# any other refuses the config, naming the key (`removed_key`).
REMOVED_KEYS: dict[str, str] = {
    "sac.reward_scale": "reward.scale",
    "ppo.reward_scale": "reward.scale",
}


def removed_key(name: str, value: Any) -> bool:
  """True for a removed key (REMOVED_KEYS) holding its identity value 1.0, which a reader
  drops; ConfigError for one holding another value; False for any other key."""
  if name not in REMOVED_KEYS:
    return False
  if not isinstance(value, bool) and isinstance(value, (int, float)) and float(value) == 1.0:
    return True
  raise ConfigError(
      f"config key {name!r} was removed: the reward a learner sees is scaled in one place, "
      f"{REMOVED_KEYS[name]} (with reward.offset and the arm factors: "
      f"swil_jax/rewards/shaping.py); this config has {name}={value!r}: drop the key and set "
      f"{REMOVED_KEYS[name]} (and reward.offset) {value!r} times their values instead")


def config_from_dict(d: dict[str, Any], base: Optional[TrainConfig] = None) -> TrainConfig:
  """Builds a TrainConfig from a nested dict; unknown keys raise ConfigError, removed ones
  are dropped or refused (`removed_key`)."""
  return _replace_nested(base or TrainConfig(), d, "")


def _replace_nested(obj: Any, d: dict[str, Any], prefix: str) -> Any:
  fields = _fields(type(obj))
  hints = typing.get_type_hints(type(obj))
  changes = {}
  for k, v in d.items():
    if removed_key(prefix + k, v):
      continue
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


# ----------------------------------------------------------------------------- reading fields

def field_value(cfg: Any, dotted: str) -> Any:
  """The value of the field `dotted` ("disc.batch_size") of a config."""
  for part in dotted.split("."):
    cfg = getattr(cfg, part)
  return cfg


def update_batch_size(fields: Sequence[str], cfg: TrainConfig) -> int:
  """The max of `cfg`'s values of the dotted `fields` (an algorithm's update batch fields:
  replay samples per imitation update); 0 for none (it makes no updates)."""
  return max((field_value(cfg, f) for f in fields), default=0)


def update_batch_formula(fields: Sequence[str]) -> str:
  """How `update_batch_size(fields, .)` reads the config, for messages."""
  return fields[0] if len(fields) == 1 else f"max({', '.join(fields)})"


class Leaf(NamedTuple):
  """One leaf field of a config: its dotted name (the flag without "--"), the dataclass
  field (its metadata: help, choices, bounds, alias), its value and its type hint."""
  name: str
  field: dataclasses.Field
  value: Any
  hint: Any


def leaf_fields(cfg: Any, prefix: str = "") -> list[Leaf]:
  """The leaf fields of a config instance (a TrainConfig or one of its sections), nested
  ones first-in-place (definition order); `prefix` goes before every name ("bc.")."""
  hints = typing.get_type_hints(type(cfg))
  out = []
  for f in dataclasses.fields(cfg):
    value = getattr(cfg, f.name)
    if dataclasses.is_dataclass(value):
      out.extend(leaf_fields(value, prefix + f.name + "."))
    else:
      out.append(Leaf(prefix + f.name, f, value, hints[f.name]))
  return out

"""Frozen configuration dataclasses and named presets.

Everything that fixes a shape or a loop length lives here and is closed over by
`make_train`, so it is static under `jax.jit`. Derived values are properties.
"""
import dataclasses
from typing import Optional

ENV_NAMES = ("ant", "halfcheetah", "hopper", "humanoid", "walker2d",
             "inverted_pendulum", "inverted_double_pendulum", "reacher",
             "point_goal")   # point_goal: a probe env for learning checks (swil_jax/probe.py)
BACKENDS = ("mjx", "positional", "generalized", "spring")
SPACES = ("s", "sa", "ss", "sas", "sas_absorbing")
DISC_LOSSES = ("max_sw", "bce")
REWARD_RULES = ("nearest", "right")       # swil_jax/reward.py: RULES
ATOM_WEIGHTS = ("unit", "1/n")
REWARD_FORMS = ("replacement", "transport", "potential")  # swil_jax/reward.py: FORMS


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

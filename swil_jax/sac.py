"""Soft actor-critic: tanh-Gaussian policy, twin Q with targets, auto alpha.

One call of `update` is one gradient step of the critic, then the actor (on
the freshly updated critic), then the temperature, then a Polyak update of the
target critic, as in the SWIL authors' SAC (CleanRL lineage). The critic
bootstraps through truncation and stops only at termination:

  y = r + discount * (1 - termination)
      * (min_j Q_target_j(s', a') - alpha * log pi(a' | s')),  a' ~ pi(. | s'),

r being the batch's reward as the learner gives it (scaled and offset, if at all, in one
place: swil_jax/rewards/shaping.py).

Observations are optionally normalized by running statistics (`Normalizer`),
kept in the SAC state and applied inside every network call.
"""
import dataclasses
from typing import Callable

import flax.linen as nn
import flax.struct
import jax
import jax.numpy as jnp
import optax

from swil_jax import optim
from swil_jax.config import POLICY_STDS, SACConfig
from swil_jax.types import Metrics, Params, Transition

# sac.policy_std "log_range": log std squashed smoothly into [LOG_STD_MIN, LOG_STD_MAX]
# (authors' SAC).
LOG_STD_MIN = -5.0
LOG_STD_MAX = 2.0
# sac.policy_std "softplus": std = softplus(raw) + SOFTPLUS_MIN_STD (Brax's SAC).
SOFTPLUS_MIN_STD = 1e-3
# Normalized observations are clipped to +-NORMALIZED_OBS_CLIP; feature std is
# floored at STD_MIN so constant features do not blow up.
NORMALIZED_OBS_CLIP = 10.0
STD_MIN = 1e-3
# Actions are clipped to +-(1 - ACTION_EPS) before atanh in `policy_log_prob`.
ACTION_EPS = 1e-6


class MLP(nn.Module):
  """ReLU MLP with optional LayerNorm after each hidden Dense."""
  hidden: tuple[int, ...]
  out_size: int
  layer_norm: bool = False

  @nn.compact
  def __call__(self, x: jax.Array) -> jax.Array:
    for width in self.hidden:
      x = nn.Dense(width)(x)
      if self.layer_norm:
        x = nn.LayerNorm()(x)
      x = nn.relu(x)
    return nn.Dense(self.out_size)(x)


def log_std_from_raw(raw: jax.Array, policy_std: str) -> jax.Array:
  """The actor's raw std outputs [..., A] -> log std [..., A] of the pre-tanh Gaussian.

  log_range (the authors' and CleanRL's SAC): LOG_STD_MIN + (LOG_STD_MAX - LOG_STD_MIN)
  (tanh(raw) + 1) / 2, a std in [e^-5, e^2], e^-1.5 = 0.22 at raw 0. softplus (Brax's
  NormalTanhDistribution): std = softplus(raw) + SOFTPLUS_MIN_STD, 0.69 at raw 0, so a
  freshly initialized actor explores about 3x wider.
  """
  if policy_std == "log_range":
    return LOG_STD_MIN + 0.5 * (LOG_STD_MAX - LOG_STD_MIN) * (jnp.tanh(raw) + 1.0)
  if policy_std == "softplus":
    return jnp.log(jax.nn.softplus(raw) + SOFTPLUS_MIN_STD)
  raise ValueError(f"sac.policy_std must be one of {POLICY_STDS}, got {policy_std!r}")


class TanhGaussianPolicy(nn.Module):
  """obs [..., O] -> (mean [..., A], log_std [..., A]) of the pre-tanh Gaussian."""
  hidden: tuple[int, ...]
  action_size: int
  policy_std: str = "log_range"

  @nn.compact
  def __call__(self, obs: jax.Array) -> tuple[jax.Array, jax.Array]:
    out = MLP(self.hidden, 2 * self.action_size)(obs)
    mean, raw_std = jnp.split(out, 2, axis=-1)
    return mean, log_std_from_raw(raw_std, self.policy_std)


class TwinQ(nn.Module):
  """(obs [..., O], action [..., A]) -> Q values [..., num_heads]."""
  hidden: tuple[int, ...]
  layer_norm: bool = False
  num_heads: int = 2

  @nn.compact
  def __call__(self, obs: jax.Array, action: jax.Array) -> jax.Array:
    x = jnp.concatenate([obs, action], axis=-1)
    heads = [MLP(self.hidden, 1, self.layer_norm)(x)[..., 0]
             for _ in range(self.num_heads)]
    return jnp.stack(heads, axis=-1)


@dataclasses.dataclass(frozen=True)
class SACNetworks:
  """The SAC modules and sizes (static; close over them, do not trace)."""
  policy: TanhGaussianPolicy
  q: TwinQ
  obs_size: int
  action_size: int


def make_networks(obs_size: int, action_size: int, cfg: SACConfig
                  ) -> SACNetworks:
  """Builds the policy and twin-Q modules.

  Args:
    obs_size: O.
    action_size: A.
    cfg: hidden sizes, the actor's std parametrization (policy_std) and whether the Q
      net uses LayerNorm.

  Returns:
    SACNetworks.
  """
  if obs_size < 1 or action_size < 1:
    raise ValueError(f'obs_size and action_size must be >= 1, got {obs_size} '
                     f'and {action_size}')
  return SACNetworks(
      policy=TanhGaussianPolicy(tuple(cfg.policy_hidden), action_size, cfg.policy_std),
      q=TwinQ(tuple(cfg.q_hidden), layer_norm=cfg.q_layer_norm),
      obs_size=obs_size, action_size=action_size)


@flax.struct.dataclass
class Normalizer:
  """Running observation statistics (Chan et al. parallel Welford).

  Attributes:
    mean: [O] running mean.
    m2: [O] running sum of squared deviations from the mean.
    count: float32 scalar, observations seen; 0 means identity.
    enabled: static; when False `update_normalizer` is a no-op and the
      normalizer stays the identity.
  """
  mean: jax.Array
  m2: jax.Array
  count: jax.Array
  enabled: bool = flax.struct.field(pytree_node=False, default=False)


@flax.struct.dataclass
class SACState:
  """Everything SAC carries through the training scan.

  Attributes:
    policy_params: policy parameters.
    q_params: twin-Q parameters.
    target_q_params: Polyak-averaged copy of q_params.
    log_alpha: float32 scalar, log of the entropy temperature.
    policy_opt_state: Adam state of the policy.
    q_opt_state: Adam state of the critic.
    alpha_opt_state: Adam state of log_alpha.
    normalizer: running observation statistics.
    steps: int32 scalar, gradient steps taken.
  """
  policy_params: Params
  q_params: Params
  target_q_params: Params
  log_alpha: jax.Array
  policy_opt_state: optax.OptState
  q_opt_state: optax.OptState
  alpha_opt_state: optax.OptState
  normalizer: Normalizer
  steps: jax.Array


def _optimizers(cfg: SACConfig
                ) -> tuple[optax.GradientTransformation, ...]:
  alpha_lr = cfg.q_lr if cfg.alpha_lr is None else cfg.alpha_lr
  return (optax.adam(cfg.policy_lr), optax.adam(cfg.q_lr), optax.adam(alpha_lr))


def init(nets: SACNetworks, key: jax.Array, cfg: SACConfig) -> SACState:
  """Initializes parameters, optimizer states and the normalizer.

  Args:
    nets: from `make_networks`.
    key: PRNG key.
    cfg: learning rates, init_alpha, normalize_observations.

  Returns:
    SACState with target_q_params == q_params and steps 0.
  """
  if cfg.init_alpha <= 0:
    raise ValueError(f'init_alpha must be > 0, got {cfg.init_alpha}')
  key_policy, key_q = jax.random.split(key)
  obs = jnp.zeros((1, nets.obs_size))
  action = jnp.zeros((1, nets.action_size))
  policy_params = nets.policy.init(key_policy, obs)
  q_params = nets.q.init(key_q, obs, action)
  log_alpha = jnp.asarray(jnp.log(cfg.init_alpha), jnp.float32)
  policy_opt, q_opt, alpha_opt = _optimizers(cfg)
  normalizer = Normalizer(
      mean=jnp.zeros((nets.obs_size,), jnp.float32),
      m2=jnp.zeros((nets.obs_size,), jnp.float32),
      count=jnp.zeros((), jnp.float32),
      enabled=cfg.normalize_observations)
  return SACState(
      policy_params=policy_params, q_params=q_params,
      target_q_params=q_params, log_alpha=log_alpha,
      policy_opt_state=policy_opt.init(policy_params),
      q_opt_state=q_opt.init(q_params),
      alpha_opt_state=alpha_opt.init(log_alpha),
      normalizer=normalizer, steps=jnp.zeros((), jnp.int32))


def update_normalizer(state: SACState, obs: jax.Array) -> SACState:
  """Folds a batch of observations into the running statistics.

  Args:
    state: SAC state.
    obs: [N, O] (or [..., O]) observations.

  Returns:
    State with updated normalizer; unchanged when normalization is disabled.
  """
  norm = state.normalizer
  if not norm.enabled:
    return state
  obs = jnp.reshape(obs, (-1, obs.shape[-1])).astype(jnp.float32)
  batch_count = jnp.asarray(obs.shape[0], jnp.float32)
  batch_mean = jnp.mean(obs, axis=0)
  batch_m2 = jnp.sum(jnp.square(obs - batch_mean), axis=0)
  total = norm.count + batch_count
  delta = batch_mean - norm.mean
  mean = norm.mean + delta * (batch_count / total)
  m2 = norm.m2 + batch_m2 + jnp.square(delta) * (norm.count * batch_count
                                                 / total)
  return state.replace(normalizer=norm.replace(mean=mean, m2=m2, count=total))


def normalize(normalizer: Normalizer, obs: jax.Array) -> jax.Array:
  """Standardizes obs [..., O] by the running statistics (identity if empty).

  Args:
    normalizer: running statistics.
    obs: [..., O].

  Returns:
    [..., O] clip((obs - mean) / max(std, STD_MIN), +-NORMALIZED_OBS_CLIP), or
    obs unchanged while count == 0.
  """
  std = jnp.maximum(jnp.sqrt(normalizer.m2 / jnp.maximum(normalizer.count, 1.0)),
                    STD_MIN)
  scaled = jnp.clip((obs - normalizer.mean) / std, -NORMALIZED_OBS_CLIP,
                    NORMALIZED_OBS_CLIP)
  return jnp.where(normalizer.count > 0, scaled, obs)


def tanh_gaussian_log_prob(mean: jax.Array, log_std: jax.Array, pre_tanh: jax.Array
                           ) -> jax.Array:
  """log density of a = tanh(u) at the Gaussian sample u, summed over the last axis.

  log N(u; mean, exp(log_std)^2) - sum log(1 - tanh(u)^2), with log(1 - tanh(u)^2) =
  2 (log 2 - u - softplus(-2 u)) (stable for large |u|). Evaluating at u, not at
  atanh(a), stays exact where tanh saturates in float32 (SAC's samples, PPO's ratios).

  Args:
    mean: [..., A] Gaussian mean.
    log_std: [..., A] Gaussian log std.
    pre_tanh: [..., A] u.

  Returns:
    [...] log pi(a|s).
  """
  u = pre_tanh
  gaussian = -0.5 * jnp.square((u - mean) / jnp.exp(log_std)) - log_std \
      - 0.5 * jnp.log(2.0 * jnp.pi)
  log_det = 2.0 * (jnp.log(2.0) - u - jax.nn.softplus(-2.0 * u))
  return jnp.sum(gaussian - log_det, axis=-1)


def _sample(nets: SACNetworks, policy_params: Params, obs: jax.Array,
            key: jax.Array) -> tuple[jax.Array, jax.Array]:
  """Reparameterized action [..., A] and its log prob [...] (obs normalized)."""
  mean, log_std = nets.policy.apply(policy_params, obs)
  u = mean + jnp.exp(log_std) * jax.random.normal(key, mean.shape, mean.dtype)
  return jnp.tanh(u), tanh_gaussian_log_prob(mean, log_std, u)


def sample_and_log_prob(nets: SACNetworks, state: SACState, obs: jax.Array,
                        key: jax.Array) -> tuple[jax.Array, jax.Array]:
  """Samples a ~ pi(.|obs) and returns (action [N, A], log pi(a|obs) [N]).

  Args:
    nets: SAC networks.
    state: SAC state (policy params, normalizer).
    obs: [N, O] raw observations.
    key: PRNG key.

  Returns:
    (action [N, A] in (-1, 1), log prob [N] computed from the pre-tanh sample).
  """
  return _sample(nets, state.policy_params, normalize(state.normalizer, obs),
                 key)


def policy_log_prob(nets: SACNetworks, state: SACState, obs: jax.Array,
                    action: jax.Array) -> jax.Array:
  """log pi(action | obs) of the tanh-Gaussian policy (for AIRL).

  Args:
    nets: SAC networks.
    state: SAC state.
    obs: [N, O] raw observations.
    action: [N, A] actions in [-1, 1]; clipped to +-(1 - ACTION_EPS) before
      atanh, so actions at the bounds get a finite (very low or high) density.

  Returns:
    [N] log densities with respect to Lebesgue measure on (-1, 1)^A.
  """
  mean, log_std = nets.policy.apply(state.policy_params,
                                    normalize(state.normalizer, obs))
  u = jnp.arctanh(jnp.clip(action, -1.0 + ACTION_EPS, 1.0 - ACTION_EPS))
  return tanh_gaussian_log_prob(mean, log_std, u)


def act(nets: SACNetworks, state: SACState, obs: jax.Array,
        key: jax.Array | None, *, deterministic: bool) -> jax.Array:
  """Policy actions for a batch of observations.

  Args:
    nets: SAC networks.
    state: SAC state.
    obs: [N, O] raw observations.
    key: PRNG key (unused, may be None, when deterministic).
    deterministic: if True, tanh(mean); else a sample of the policy.

  Returns:
    [N, A] actions in [-1, 1].
  """
  if deterministic:
    mean, _ = nets.policy.apply(state.policy_params,
                                normalize(state.normalizer, obs))
    return jnp.tanh(mean)
  if key is None:
    raise ValueError('act needs a key when deterministic=False')
  action, _ = sample_and_log_prob(nets, state, obs, key)
  return action


def make_policy_fn(nets: SACNetworks, state: SACState,
                   deterministic: bool = True) -> Callable[..., jax.Array]:
  """Closes `act` over the current params.

  Args:
    nets: SAC networks.
    state: SAC state.
    deterministic: True gives obs [N, O] -> action [N, A] (tanh of mean);
      False gives (obs, key) -> sampled action.

  Returns:
    The policy function.
  """
  if deterministic:
    return lambda obs: act(nets, state, obs, None, deterministic=True)
  return lambda obs, key: act(nets, state, obs, key, deterministic=False)


def update(nets: SACNetworks, state: SACState, batch: Transition,
           key: jax.Array, cfg: SACConfig, *, axis_name: str | None = None,
           actor_step: bool | None = None) -> tuple[SACState, Metrics]:
  """One gradient step of critic, actor and temperature, then Polyak.

  Args:
    nets: SAC networks.
    state: SAC state.
    batch: Transition [B, ...]; `reward` is used as is (the trainer relabels
      it with the imitation reward first), termination stops bootstrapping,
      truncation does not.
    key: PRNG key.
    cfg: discount, tau, learning rates, target entropy scale.
    axis_name: data parallelism (swil_jax/sharding.py): when set, every
      gradient and metric is `pmean`ed over this mapped axis, so each device
      takes the step of the loss on the concatenation of the per-device
      batches (all losses are batch means; equal batch sizes). Needs
      per-device gradients: shard_map(check_vma=False), pmap or
      vmap(axis_name=...).
    actor_step: whether this update steps the actor and temperature, when the
      caller knows it statically (an update schedule whose length is a multiple
      of cfg.policy_delay: `offpolicy` passes True on the first update of each
      group of policy_delay and False on the rest, so the actor's forward and
      backward pass are not computed on the updates that discard them). None:
      decided at run time from state.steps % cfg.policy_delay (both computed,
      one kept). Both give the same parameters.

  Returns:
    (new state, metrics: q_loss, alpha (before the step), q_mean (mean Q(s, a)
    over heads and batch), target_q_mean (mean TD target), and, unless
    actor_step is False, policy_loss, alpha_loss and entropy (estimate,
    -mean log pi of the actor's batch)).
  """
  if actor_step is not None and cfg.policy_delay == 1 and not actor_step:
    raise ValueError("actor_step=False with policy_delay 1: every update steps the actor")
  mean = ((lambda tree: jax.lax.pmean(tree, axis_name)) if axis_name
          else (lambda tree: tree))
  policy_opt, q_opt, alpha_opt = _optimizers(cfg)
  key_next, key_actor = jax.random.split(key)
  alpha = jnp.exp(state.log_alpha)
  obs = normalize(state.normalizer, batch.observation)
  next_obs = normalize(state.normalizer, batch.next_observation)

  # Critic.
  next_action, next_log_prob = _sample(nets, state.policy_params, next_obs,
                                       key_next)
  next_q = jnp.min(nets.q.apply(state.target_q_params, next_obs, next_action),
                   axis=-1)
  target = jax.lax.stop_gradient(
      batch.reward + cfg.discount
      * (1.0 - batch.termination) * (next_q - alpha * next_log_prob))

  def q_loss_fn(q_params):
    q = nets.q.apply(q_params, obs, batch.action)           # [B, 2]
    loss = jnp.sum(jnp.mean(jnp.square(q - target[:, None]), axis=0))
    return loss, q

  q_params, q_opt_state, q_loss, q = optim.gradient_step(
      q_loss_fn, state.q_params, state.q_opt_state, q_opt, reduce=mean)

  target_q_params = optax.incremental_update(q_params, state.target_q_params,
                                             cfg.tau)
  metrics = {'q_loss': q_loss, 'alpha': alpha, 'q_mean': jnp.mean(q),
             'target_q_mean': jnp.mean(target)}
  if actor_step is False:   # a critic-only update of a static policy-delay schedule
    new_state = state.replace(q_params=q_params, target_q_params=target_q_params,
                              q_opt_state=q_opt_state, steps=state.steps + 1)
    return new_state, mean(metrics)

  # Actor, on the updated critic.
  def policy_loss_fn(policy_params):
    action, log_prob = _sample(nets, policy_params, obs, key_actor)
    q_pi = jnp.min(nets.q.apply(q_params, obs, action), axis=-1)
    return jnp.mean(alpha * log_prob - q_pi), log_prob

  policy_params, policy_opt_state, policy_loss, log_prob = optim.gradient_step(
      policy_loss_fn, state.policy_params, state.policy_opt_state, policy_opt, reduce=mean)

  # Temperature: drives the entropy -E[log pi] toward target_entropy.
  target_entropy = -cfg.target_entropy_scale * nets.action_size
  entropy_gap = jax.lax.stop_gradient(log_prob + target_entropy)

  def alpha_loss_fn(log_alpha):
    return -jnp.mean(jnp.exp(log_alpha) * entropy_gap), None

  if cfg.learn_alpha:
    log_alpha, alpha_opt_state, alpha_loss, _ = optim.gradient_step(
        alpha_loss_fn, state.log_alpha, state.alpha_opt_state, alpha_opt, reduce=mean)
  else:   # a fixed temperature: no step; log alpha and its Adam state stay put
    log_alpha, alpha_opt_state = state.log_alpha, state.alpha_opt_state
    alpha_loss = alpha_loss_fn(state.log_alpha)[0]

  if cfg.policy_delay > 1 and actor_step is None:
    # actor and temperature step on every policy_delay-th update (decided at run time)
    step_actor = state.steps % cfg.policy_delay == 0
    keep = lambda new, old: jax.tree.map(lambda a, b: jnp.where(step_actor, a, b), new, old)
    policy_params, policy_opt_state = keep((policy_params, policy_opt_state),
                                           (state.policy_params, state.policy_opt_state))
    log_alpha, alpha_opt_state = keep((log_alpha, alpha_opt_state),
                                      (state.log_alpha, state.alpha_opt_state))

  new_state = state.replace(
      policy_params=policy_params, q_params=q_params,
      target_q_params=target_q_params, log_alpha=log_alpha,
      policy_opt_state=policy_opt_state, q_opt_state=q_opt_state,
      alpha_opt_state=alpha_opt_state, steps=state.steps + 1)
  metrics.update(policy_loss=policy_loss, alpha_loss=alpha_loss,
                 entropy=-jnp.mean(log_prob))
  return new_state, mean(metrics)

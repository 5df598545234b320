"""The projection network g = psi o phi and its two training losses.

phi is a feature MLP, psi a linear head with K outputs: the K generalized slices of
the paper (Section 3.1). The same module doubles as the discriminator of the GAIL
family (K = 1 logit).

Losses (both minimised):
  * "max_sw": the authors' code maximises the sliced distance directly,
    loss = -sqrt(sum_{k, i} (sort(g(x_pi))_k,i - sort(g(x_e))_k,i)^2).
  * "bce": the paper's text (Algorithm 1) and the authors' default ("surr_loss"):
    every slice output is a logit of a binary classifier expert-vs-policy, loss = mean
    over samples and slices of BCE. `DiscConfig.expert_label` orients it (authors':
    expert 0, policy 1).
With `DiscConfig.bounded` a tanh follows psi, so projections (and BCE logits) lie in
[-1, 1], as in the authors' code.
Either can add a gradient penalty (|grad_x g_k| - 1)^2 on random interpolates.

Spectral normalisation keeps one power-iteration vector per layer in the
"batch_stats" collection (flax's `nn.SpectralNorm`), refreshed on every update.
"""
from typing import Any, Callable

import flax
import flax.linen as nn
import jax
import jax.numpy as jnp
import optax

from swil_jax import optim
from swil_jax import config as config_lib
from swil_jax.config import DiscConfig

_ACTIVATIONS: dict[str, Callable[[jax.Array], jax.Array]] = {
    "tanh": jnp.tanh, "relu": nn.relu, "elu": nn.elu, "silu": nn.silu,
}
assert tuple(_ACTIVATIONS) == config_lib.ACTIVATIONS


class ProjectionNet(nn.Module):
  """g(x) = psi(phi(x)): [N, d] -> [N, K]."""
  hidden: tuple[int, ...]
  num_outputs: int
  activation: str = "tanh"
  spectral_norm: bool = False
  bounded: bool = False         # tanh after psi: outputs in [-1, 1]

  @nn.compact
  def __call__(self, x: jax.Array, *, update_stats: bool = False) -> jax.Array:
    act = _ACTIVATIONS[self.activation]

    def dense(features: int, name: str) -> Callable[[jax.Array], jax.Array]:
      layer = nn.Dense(features, name=name)
      if not self.spectral_norm:
        return layer
      sn = nn.SpectralNorm(layer, name=f"sn_{name}")
      return lambda h: sn(h, update_stats=update_stats)

    h = x
    for i, width in enumerate(self.hidden):
      h = act(dense(width, f"phi_{i}")(h))
    out = dense(self.num_outputs, "psi")(h)
    return jnp.tanh(out) if self.bounded else out


@flax.struct.dataclass
class DiscState:
  """Variables ({"params", maybe "batch_stats"}) and optimizer state of g."""
  variables: Any
  opt_state: Any


@flax.struct.dataclass
class DiscNets:
  module: ProjectionNet = flax.struct.field(pytree_node=False)
  optimizer: optax.GradientTransformation = flax.struct.field(pytree_node=False)


def make_nets(cfg: DiscConfig, *, num_outputs: int | None = None) -> DiscNets:
  """Builds the module and optimizer from the config (K = cfg.num_slices by default)."""
  module = ProjectionNet(hidden=tuple(cfg.hidden),
                         num_outputs=num_outputs or cfg.num_slices,
                         activation=cfg.activation,
                         spectral_norm=cfg.spectral_norm,
                         bounded=cfg.bounded)
  return DiscNets(module=module, optimizer=optax.adam(cfg.learning_rate))


def init(nets: DiscNets, key: jax.Array, feature_size: int) -> DiscState:
  """Initial variables for inputs of size `feature_size`."""
  variables = nets.module.init(key, jnp.zeros((1, feature_size)))
  variables = flax.core.unfreeze(variables)
  return DiscState(variables=variables,
                   opt_state=nets.optimizer.init(variables["params"]))


def apply(nets: DiscNets, variables: Any, x: jax.Array) -> jax.Array:
  """Projects features x [N, d] to slices [N, K] (no state update)."""
  return nets.module.apply(variables, x)


def _apply_train(nets: DiscNets, params: Any, rest: Any, x: jax.Array
                 ) -> tuple[jax.Array, Any]:
  if "batch_stats" in rest:
    out, updates = nets.module.apply({"params": params, **rest}, x, update_stats=True,
                                     mutable=["batch_stats"])
    return out, {**rest, **updates}
  return nets.module.apply({"params": params, **rest}, x), rest


def max_sw_loss(proj_policy: jax.Array, proj_expert: jax.Array) -> jax.Array:
  """Authors' loss: -sqrt(sum over atoms and slices of squared sorted differences).

  Args:
    proj_policy: [N, K] projected replay samples.
    proj_expert: [N, K] projected expert samples (same N).
  Returns:
    scalar loss.
  """
  diff = jnp.sort(proj_policy, axis=0) - jnp.sort(proj_expert, axis=0)
  return -jnp.sqrt(jnp.sum(diff ** 2) + 1e-12)


def bce_loss(logits_policy: jax.Array, logits_expert: jax.Array, *,
             expert_label: float = 1.0, label_smoothing: float = 0.0) -> jax.Array:
  """Binary cross-entropy, expert labelled `expert_label`, policy 1 - expert_label.

  Averaged over samples and slices (for equal batch sizes, the mean over the
  concatenated batch, as the authors' `binary_cross_entropy_with_logits`).

  Args:
    logits_policy: [N, K]; logits_expert: [M, K].
    expert_label: 1.0 (default) or 0.0 (the authors' orientation).
    label_smoothing: eps; the targets y become y (1 - eps) + eps / 2, so the loss of a
      perfectly separated pair is smallest at the logits +-log((2 - eps) / eps).
  """
  smooth = lambda y: y * (1.0 - label_smoothing) + 0.5 * label_smoothing
  return 0.5 * (jnp.mean(optax.sigmoid_binary_cross_entropy(logits_expert,
                                                            smooth(expert_label)))
                + jnp.mean(optax.sigmoid_binary_cross_entropy(logits_policy,
                                                              smooth(1.0 - expert_label))))


def gradient_penalty(g: Callable[[jax.Array], jax.Array], x_policy: jax.Array,
                     x_expert: jax.Array, key: jax.Array) -> jax.Array:
  """mean over samples and slices of (|d g_k / dx| - 1)^2 at random interpolates.

  Args:
    g: maps one sample [d] to [K].
    x_policy, x_expert: [N, d].
  """
  eps = jax.random.uniform(key, (x_policy.shape[0], 1))
  x = eps * x_policy + (1.0 - eps) * x_expert
  jac = jax.vmap(jax.jacrev(g))(x)            # [N, K, d]
  norms = jnp.sqrt(jnp.sum(jac ** 2, axis=-1) + 1e-12)
  return jnp.mean((norms - 1.0) ** 2)


def update(nets: DiscNets, state: DiscState, x_policy: jax.Array, x_expert: jax.Array,
           key: jax.Array, cfg: DiscConfig, *, axis_name: str | None = None
           ) -> tuple[DiscState, dict[str, jax.Array]]:
  """One gradient step on the projection loss.

  Args:
    x_policy: [N, d] replay features; x_expert: [N, d] expert features.
    axis_name: data parallelism: when set, the gradients, the refreshed
      "batch_stats" and the metrics are `pmean`ed over this mapped axis (needs
      per-device gradients: shard_map(check_vma=False), pmap or vmap). For the
      "bce" loss (a batch mean) that is the step on the concatenated per-device
      batches (the gradient penalty, also a mean, draws its interpolates per
      device); "max_sw" sorts its batch, so it is the mean of the per-device
      max-SW gradients, not the concatenated batch's.
  Returns:
    new state, metrics {disc_loss, disc_gp, disc_sw (sliced W2^2 on the batch)}.
  """
  mean = (lambda tree: jax.lax.pmean(tree, axis_name)) if axis_name else (lambda tree: tree)
  rest = {k: v for k, v in state.variables.items() if k != "params"}

  def loss_fn(params):
    both = jnp.concatenate([x_policy, x_expert], axis=0)
    out, new_rest = _apply_train(nets, params, rest, both)
    p, e = out[: x_policy.shape[0]], out[x_policy.shape[0]:]
    base = (max_sw_loss(p, e) if cfg.loss == "max_sw"
            else bce_loss(p, e, expert_label=float(cfg.expert_label),
                          label_smoothing=cfg.label_smoothing))
    gp = jnp.zeros(())
    if cfg.gradient_penalty > 0.0:
      single = lambda x: nets.module.apply({"params": params, **new_rest}, x[None])[0]
      gp = gradient_penalty(single, x_policy, x_expert, key)
    sw = jnp.mean((jnp.sort(p, axis=0) - jnp.sort(e, axis=0)) ** 2)
    return base + cfg.gradient_penalty * gp, (new_rest, base, gp, sw)

  params, opt_state, _, (new_rest, base, gp, sw) = optim.gradient_step(
      loss_fn, state.variables["params"], state.opt_state, nets.optimizer, reduce=mean)
  new_rest = mean(new_rest)
  new_state = state.replace(variables={"params": params, **new_rest}, opt_state=opt_state)
  return new_state, mean({"disc_loss": base, "disc_gp": gp, "disc_sw2": sw})

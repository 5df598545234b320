"""One gradient step, shared by every learner and discriminator.

`gradient_step` is grad -> (optional reduction, e.g. a pmean over devices) ->
optimizer.update -> apply, the block that sac.py, rewards/projection.py,
rewards/baselines.py, learners/bc.py and learners/ppo.py each wrote by hand.
"""
from typing import Any, Callable, Optional

import jax
import optax

Params = Any


def gradient_step(loss_fn: Callable[[Params], tuple[jax.Array, Any]], params: Params,
                  opt_state: Any, optimizer: optax.GradientTransformation, *,
                  reduce: Optional[Callable[[Any], Any]] = None
                  ) -> tuple[Params, Any, jax.Array, Any]:
  """One optimizer step on `loss_fn(params) -> (loss, aux)`.

  Args:
    loss_fn: params -> (scalar loss, aux); differentiated with respect to params.
    params: the parameters (any pytree).
    opt_state: `optimizer`'s state for params.
    optimizer: an optax transformation.
    reduce: applied to the gradients before the update (e.g. `lax.pmean` over a device
      axis); None = as they are.
  Returns:
    (new params, new opt_state, loss, aux).
  """
  (loss, aux), grads = jax.value_and_grad(loss_fn, has_aux=True)(params)
  if reduce is not None:
    grads = reduce(grads)
  updates, opt_state = optimizer.update(grads, opt_state, params)
  return optax.apply_updates(params, updates), opt_state, loss, aux

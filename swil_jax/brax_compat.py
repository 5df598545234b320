"""Brax trainers on jax >= 0.10, and saved Brax expert policies.

Two things live here:

1. `install_shims()`: brax 0.14.2's trainers (`brax.training.agents.ppo`,
   `...sac`, `brax.training.pmap.bcast_local_devices`) call
   `jax.device_put_replicated`, which jax 0.10 removed (accessing it raises
   `AttributeError`). The shim puts back a function with the same contract:
   every leaf gets a new leading axis of size `len(devices)`, one copy per
   device, sharded along that axis (what `jax.pmap` expects). It also stops
   two needless recompilations measured on jax 0.10.2 (`jax_log_compiles`,
   hopper, 4 evals): Brax's jitted eval unroll compiled at *every* eval (its
   inputs alternated between uncommitted, weak-typed and differently
   meshed arrays), and the PPO/SAC training epoch compiled twice (the
   replicated initial state and the epoch's outputs had different meshes).
   And `PipelineEnv.observation_size` becomes a shape inference instead of an
   op-by-op reset (about a minute for an MJX env on CPU).
2. Saving and loading the policy of a Brax-trained expert (PPO or SAC; both
   use a tanh-Gaussian policy): an orbax checkpoint `policy/` holding
   `{"normalizer": {"mean", "std"}, "policy": <flax params>}` plus
   `policy.json` naming the algorithm and the network factory's arguments, so
   that `load_expert_policy` rebuilds the deterministic `obs -> action`
   function without the trainer. (A training run's own SAC policy, a
   different format in the same `policy.json` + `policy/` layout, is loaded
   by `swil_jax.policy.load_policy`.)
"""
import dataclasses
import hashlib
import json
import os
import pathlib
import shutil
from typing import Any, Callable, Mapping, NamedTuple, Optional, Sequence, Union

import jax
import jax.numpy as jnp
import numpy as np

from swil_jax import fileio
from swil_jax.fileio import POLICY_DIR, POLICY_JSON

PathLike = Union[str, os.PathLike]

ALGOS = ("ppo", "sac")
_ACTIVATIONS = ("swish", "relu", "tanh", "elu", "silu")
_BRAX_PMAP_AXIS = "i"


# ----------------------------------------------------------------------------
# Shims.


def replicate(tree: Any, devices: Sequence[jax.Device]) -> Any:
  """`jax.device_put_replicated` for jax >= 0.10.

  Args:
    tree: a pytree of arrays / scalars, leaf shapes S.
    devices: the devices to replicate over (D of them).

  Returns:
    The pytree with leaves of shape [D, *S], sharded one row per device
    (a `NamedSharding` over a 1-D mesh of `devices`), so `jax.pmap` over
    those devices takes row d on device d without a copy.

  Raises:
    ValueError: `devices` is empty.
  """
  devices = list(devices)
  if not devices:
    raise ValueError("replicate: devices must be a non-empty sequence")
  # Brax pmaps over axis "i" (`_PMAP_AXIS_NAME`); the epoch's outputs carry
  # a mesh with that name, so the initial state must too, or the second epoch
  # compiles again.
  mesh = jax.sharding.Mesh(np.array(devices), (_BRAX_PMAP_AXIS,))
  sharding = jax.sharding.NamedSharding(
      mesh, jax.sharding.PartitionSpec(_BRAX_PMAP_AXIS))

  def put(leaf):
    leaf = jnp.asarray(leaf)
    stacked = jnp.broadcast_to(leaf[None], (len(devices),) + leaf.shape)
    return jax.device_put(stacked, sharding)

  return jax.tree_util.tree_map(put, tree)


def _has_device_put_replicated() -> bool:
  try:
    getattr(jax, "device_put_replicated")
  except AttributeError:
    return False
  return True


def _canonical(tree: Any, device: jax.Device) -> Any:
  """Strong-typed copies of every leaf, committed to one device."""

  def leaf(x):
    x = jnp.asarray(x)
    if not jax.dtypes.issubdtype(x.dtype, jax.dtypes.prng_key):
      x = jnp.astype(x, x.dtype)  # drops weak_type
    return jax.device_put(x, device)

  return jax.tree_util.tree_map(leaf, tree)


def _patch_evaluator() -> None:
  """Makes `acting.Evaluator`'s eval unroll compile once, not every eval."""
  from brax.training import acting  # pylint: disable=g-import-not-at-top
  original_init = acting.Evaluator.__init__

  def __init__(self, *args, **kwargs):
    original_init(self, *args, **kwargs)
    unroll = self._generate_eval_unroll
    device = jax.local_devices()[0]

    def canonical_unroll(state, policy_params, key):
      return unroll(_canonical(state, device), _canonical(policy_params, device),
                    _canonical(key, device))

    self._generate_eval_unroll = canonical_unroll

  __init__.__doc__ = original_init.__doc__
  acting.Evaluator.__init__ = __init__


def _patch_observation_size() -> None:
  """`PipelineEnv.observation_size` by shape inference instead of a reset.

  Brax's property runs `reset` op by op (48 s for MJX hopper, 75 s for MJX
  humanoid on our CPU; SAC's trainer reads it); `jax.eval_shape` gives the
  same shape in 1-3 s.
  """
  from brax.envs import base  # pylint: disable=g-import-not-at-top

  def observation_size(self):
    obs = jax.eval_shape(self.unwrapped.reset, jax.random.PRNGKey(0)).obs
    if isinstance(obs, jax.ShapeDtypeStruct):
      return obs.shape[-1]
    return jax.tree_util.tree_map(lambda x: x.shape, obs)

  base.PipelineEnv.observation_size = property(
      observation_size, doc=base.PipelineEnv.observation_size.__doc__)


def install_shims() -> bool:
  """Makes brax 0.14's trainers (PPO, SAC) run on jax >= 0.10. Idempotent.

  Installs `jax.device_put_replicated` (= `replicate`) when jax lacks it,
  wraps `brax.training.acting.Evaluator` so its eval unroll sees strong-typed,
  single-device inputs (one compilation instead of one per eval), and makes
  `PipelineEnv.observation_size` a shape inference (seconds, not a minute,
  for MJX envs). Call before the trainers run (importing them first is fine:
  they look these up at call time).

  Returns:
    True if this call installed the shims, False if they were already in
    place.
  """
  if getattr(jax, "_swil_jax_shims", False):
    return False
  if not _has_device_put_replicated():
    jax.device_put_replicated = replicate
  _patch_evaluator()
  _patch_observation_size()
  jax._swil_jax_shims = True
  return True


# ----------------------------------------------------------------------------
# Policy specs, save and load.


@dataclasses.dataclass(frozen=True)
class PolicySpec:
  """What `load_expert_policy` needs to rebuild a Brax policy network.

  Attributes:
    algo: "ppo" or "sac" (which Brax network factory made the params).
    obs_size: O.
    action_size: A.
    normalize_observations: whether observations go through the saved
      running mean/std before the network.
    network_kwargs: JSON-serializable keyword arguments of the factory
      (`ppo_networks.make_ppo_networks` / `sac_networks.make_sac_networks`),
      e.g. {"policy_hidden_layer_sizes": [32, 32, 32, 32],
      "activation": "swish"}; activations are named ("swish", "relu", ...).
  """
  algo: str
  obs_size: int
  action_size: int
  normalize_observations: bool
  network_kwargs: Mapping[str, Any] = dataclasses.field(default_factory=dict)

  def __post_init__(self):
    if self.algo not in ALGOS:
      raise ValueError(f"PolicySpec.algo must be one of {ALGOS}, got "
                       f"{self.algo!r}")
    for name in ("obs_size", "action_size"):
      value = getattr(self, name)
      if not isinstance(value, int) or isinstance(value, bool) or value < 1:
        raise ValueError(f"PolicySpec.{name} must be a positive int, got "
                         f"{value!r}")
    act = self.network_kwargs.get("activation")
    if act is not None and act not in _ACTIVATIONS:
      raise ValueError(f"PolicySpec.network_kwargs['activation'] must be one "
                       f"of {_ACTIVATIONS}, got {act!r}")


def factory_kwargs(spec: PolicySpec) -> dict:
  from flax import linen  # pylint: disable=g-import-not-at-top
  kwargs = {}
  for key, value in spec.network_kwargs.items():
    if key == "activation":
      value = getattr(linen, value)
    elif isinstance(value, list):
      value = tuple(value)
    kwargs[key] = value
  return kwargs


def make_networks(spec: PolicySpec):
  """The Brax networks (PPONetworks or SACNetworks) a spec describes."""
  from brax.training.acme import running_statistics  # pylint: disable=g-import-not-at-top
  from brax.training import types as brax_types  # pylint: disable=g-import-not-at-top
  if spec.normalize_observations:
    preprocess = running_statistics.normalize
  else:
    preprocess = brax_types.identity_observation_preprocessor
  kwargs = factory_kwargs(spec)
  if spec.algo == "ppo":
    from brax.training.agents.ppo import networks as ppo_networks  # pylint: disable=g-import-not-at-top
    return ppo_networks.make_ppo_networks(
        spec.obs_size, spec.action_size,
        preprocess_observations_fn=preprocess, **kwargs)
  from brax.training.agents.sac import networks as sac_networks  # pylint: disable=g-import-not-at-top
  return sac_networks.make_sac_networks(
      spec.obs_size, spec.action_size,
      preprocess_observations_fn=preprocess, **kwargs)


def _abstract_tree(spec: PolicySpec) -> dict:
  """Shapes/dtypes of the saved tree, from a throwaway init of the network."""
  nets = make_networks(spec)
  policy = jax.eval_shape(nets.policy_network.init, jax.random.PRNGKey(0))
  vec = jax.ShapeDtypeStruct((spec.obs_size,), jnp.float32)
  return {"normalizer": {"mean": vec, "std": vec}, "policy": policy}


def params_checksum(tree: Any) -> str:
  """sha256 over a pytree's leaves (tree order; shape, dtype and bytes).

  Args:
    tree: a pytree of arrays.

  Returns:
    Hex digest, independent of the on-disk layout (orbax metadata carry
    timestamps, so file hashes change on every save; this does not).
  """
  h = hashlib.sha256()
  leaves, treedef = jax.tree_util.tree_flatten(tree)
  h.update(str(treedef).encode())
  for leaf in leaves:
    a = np.ascontiguousarray(np.asarray(leaf))
    h.update(f"{a.shape}{a.dtype.str}".encode())
    h.update(a.tobytes())
  return h.hexdigest()


def files_checksum(directory: PathLike) -> str:
  """sha256 over every file under `directory` (sorted relative paths + bytes).

  Args:
    directory: e.g. an expert dir's `policy/`.

  Returns:
    Hex digest of the files as they are on disk.

  Raises:
    FileNotFoundError: `directory` is not a directory.
  """
  directory = pathlib.Path(directory)
  if not directory.is_dir():
    raise FileNotFoundError(f"{directory}: not a directory")
  h = hashlib.sha256()
  for path in sorted(p for p in directory.rglob("*") if p.is_file()):
    rel = path.relative_to(directory).as_posix()
    h.update(rel.encode() + b"\0")
    h.update(hashlib.sha256(path.read_bytes()).digest())
  return h.hexdigest()


def save_policy(directory: PathLike, spec: PolicySpec, normalizer_params: Any,
                policy_params: Any, *, info: Optional[Mapping[str, Any]] = None
                ) -> pathlib.Path:
  """Writes `directory/policy/` (orbax) and `directory/policy.json`.

  The checkpoint is written next to the old one and swapped in, so a killed
  process leaves either the old or the new policy, and `policy.json` is
  replaced after the checkpoint (it records the step it belongs to).

  Args:
    directory: the expert directory (created if missing).
    spec: how to rebuild the network.
    normalizer_params: Brax's `RunningStatisticsState` (or anything with
      `.mean` and `.std`, [O] each).
    policy_params: the policy network's flax params.
    info: extra JSON-serializable keys for policy.json (step, eval return...).

  Returns:
    The path of `policy/`.
  """
  import orbax.checkpoint as ocp  # pylint: disable=g-import-not-at-top
  directory = pathlib.Path(directory).absolute()
  directory.mkdir(parents=True, exist_ok=True)
  tree = {
      "normalizer": {
          "mean": np.asarray(normalizer_params.mean, np.float32),
          "std": np.asarray(normalizer_params.std, np.float32),
      },
      "policy": jax.tree_util.tree_map(np.asarray, policy_params),
  }
  for name in ("mean", "std"):
    if tree["normalizer"][name].shape != (spec.obs_size,):
      raise ValueError(f"save_policy: normalizer {name} has shape "
                       f"{tree['normalizer'][name].shape}, spec says obs_size "
                       f"{spec.obs_size}")
  final = directory / POLICY_DIR
  staging = directory / f".{POLICY_DIR}.new"
  if staging.exists():
    shutil.rmtree(staging)
  ckptr = ocp.StandardCheckpointer()
  ckptr.save(staging, tree)
  ckptr.wait_until_finished()
  if final.exists():
    shutil.rmtree(final)
  os.rename(staging, final)
  meta = {**dataclasses.asdict(spec), "params_sha256": params_checksum(tree),
          **dict(info or {})}
  meta["network_kwargs"] = dict(spec.network_kwargs)
  fileio.write_json_atomic(directory / POLICY_JSON, meta)
  return final


class LoadedPolicy(NamedTuple):
  """A saved expert policy, ready to act.

  Attributes:
    act: jitted deterministic policy, observations [..., O] float32 ->
      actions [..., A] in [-1, 1] (tanh of the Gaussian mean).
    spec: the network description.
    params: {"normalizer": {"mean", "std"}, "policy": ...} as restored.
    info: the whole policy.json.
  """
  act: Callable[[jax.Array], jax.Array]
  spec: PolicySpec
  params: Any
  info: dict


def read_spec(directory: PathLike) -> tuple[PolicySpec, dict]:
  """Reads `directory/policy.json`.

  Args:
    directory: an expert directory (or a copy of its policy files).

  Returns:
    (spec, the whole JSON object).

  Raises:
    FileNotFoundError: policy.json or policy/ missing.
    ValueError: policy.json malformed.
  """
  directory = pathlib.Path(directory)
  path = directory / POLICY_JSON
  if not path.is_file():
    raise FileNotFoundError(f"{path}: missing (not an expert directory?)")
  if not (directory / POLICY_DIR).is_dir():
    raise FileNotFoundError(f"{directory / POLICY_DIR}: missing checkpoint")
  info = json.loads(path.read_text())
  fields = [f.name for f in dataclasses.fields(PolicySpec)]
  missing = [f for f in fields if f not in info]
  if missing:
    raise ValueError(f"{path}: missing key(s) {missing}")
  spec = PolicySpec(**{f: info[f] for f in fields})
  return spec, info


def load_expert_policy(directory: PathLike) -> LoadedPolicy:
  """Restores a saved expert and returns its deterministic policy.

  Args:
    directory: holds policy.json and policy/ (an expert dir written by
      experiments/train_expert.py, or data/<env>/expert_policy/).

  Returns:
    A `LoadedPolicy`; `act(obs)` is jitted and works for any leading dims.

  Raises:
    FileNotFoundError, ValueError: missing or malformed files; ValueError also
      when the restored parameters' checksum differs from policy.json's.
  """
  directory = pathlib.Path(directory).absolute()
  spec, info = read_spec(directory)
  params = fileio.restore_policy_checkpoint(directory, _abstract_tree(spec))
  want = info.get("params_sha256")
  got = params_checksum(params)
  if want is not None and want != got:
    raise ValueError(f"{directory}: restored parameters have sha256 {got} but "
                     f"{POLICY_JSON} records {want}")
  nets = make_networks(spec)
  from brax.training.acme import running_statistics  # pylint: disable=g-import-not-at-top
  norm = running_statistics.NestedMeanStd(
      mean=jnp.asarray(params["normalizer"]["mean"]),
      std=jnp.asarray(params["normalizer"]["std"]))
  policy_params = params["policy"]
  dist = nets.parametric_action_distribution

  @jax.jit
  def act(obs: jax.Array) -> jax.Array:
    logits = nets.policy_network.apply(norm, policy_params, obs)
    return dist.mode(logits)

  return LoadedPolicy(act=act, spec=spec, params=params, info=info)

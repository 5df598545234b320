"""Device layouts (swil_jax/sharding.py) on CPU with 4 forced host devices.

The device count is fixed when JAX starts, and other test files start JAX in this
pytest process with one device, so every multi-device check runs in a subprocess
with XLA_FLAGS=--xla_force_host_platform_device_count=4. Each subprocess prints one
JSON line of measured numbers; the assertions are made here on those numbers. The
4-device checks of the default suite (seeds, HLO, update hooks) share ONE subprocess
(`four_devices`, a module fixture): Python, JAX and the env are started once, and each
check reports its own numbers (or its own traceback) to its own test.

Measured differences (JAX_ENABLE_X64=1 in the subprocess, tiny config of
tests/test_train.py, 2 chunks; the seed check on point_goal with 32x32 nets, the env
checks on inverted_pendulum). Under x64 the envs and activations are float64 but flax keeps
parameters (and Adam states) in float32, so differences are float32 rounding of the
params carried through training:
  seeds sharded 2 per device vs all 8 seeds on one device: 3e-9 to 5e-8 relative in the
    losses, 1.2e-7 absolute in the policy params (the per-device program is the batched
    program with 2 instead of 8 seeds; XLA rounds the two differently, as for vmap vs
    single seed in tests/test_arms.py);
  envs over 4 devices vs the same 4-shard program vmapped on one device (SWIL): 6e-7
    absolute in params, 2e-7 relative in metrics; SAC alone with params cast to
    float64: 1e-15;
  envs over 1 device vs the plain program (float32): bitwise equal.
"""
import json
import os
import socket
import subprocess
import sys
import textwrap
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
import pytest

from conftest import JAX_CACHE_ENV

TESTS = Path(__file__).resolve().parent

_HEADER = """
import dataclasses, json, sys
from swil_jax import sharding
MULTI = sharding.maybe_initialize_distributed()   # before anything touches a device
import jax, jax.numpy as jnp, numpy as np
from jax.sharding import PartitionSpec as P
sys.path.insert(0, {tests!r})
from test_train import tiny
from swil_jax import train as T, rollout
from swil_jax import demos as demos_lib
from conftest import GOAL_ENV
from swil_jax.learners import offpolicy
from swil_jax import algorithms
assert len(jax.local_devices()) == {devices}, jax.local_devices()
assert jax.config.jax_enable_x64 == {x64}
def out(**kw):
  print(json.dumps(kw))
# The seed and HLO checks' run: tiny SAC on point_goal (swil_jax/probe.py, pure jax.numpy),
# whose programs compile in a fifth of inverted_pendulum's time, and 32x32 nets (tiny's
# 256x256 ran half of the two trainings' time); the layout checked does not depend on the
# env or the widths.
GOAL_SAC = tiny(None, env=GOAL_ENV, total_steps=456, log_every=100, eval_every=100,
               sac=dataclasses.replace(tiny().sac, policy_hidden=(32, 32), q_hidden=(32, 32)))
# The update-hook and HLO checks compile without LLVM's optimization passes, as the rest of
# the suite does (XLA_FLAGS here are XLA's defaults, for the seed check's tolerances): what
# they check is exact math (a mean of gradients) and the partitioner's collectives, which
# LLVM does not change; their programs compile in about a third of the time.
OPT0 = dict(xla_backend_optimization_level=0, xla_llvm_disable_expensive_passes=True)
def opt0_jit(f):
  return lambda *args: jax.jit(f).lower(*args).compile(compiler_options=OPT0)(*args)
"""


def _subprocess(script: str, *, x64: bool, devices: int, timeout: int,
                extra_env: dict | None = None) -> dict:
  """Runs `script` in a fresh Python with `devices` CPU devices; returns its last JSON line."""
  # XLA's default flags, not the suite's fast-compile ones (the script imports conftest,
  # which would add them unless SWIL_TEST_XLA_OPT=1): the seed check's tolerances are the
  # rounding of the 2- vs 8-seed programs as XLA optimizes them (<= 1e-7 relative with the
  # 32x32 nets); compiled without LLVM's passes (256x256 nets) they differed by up to 3.3e-4.
  env = {k: v for k, v in os.environ.items() if not k.startswith(("XLA_", "JAX_"))}
  env.update(JAX_PLATFORMS="cpu", XLA_FLAGS=f"--xla_force_host_platform_device_count={devices}",
             SWIL_TEST_XLA_OPT="1",
             JAX_ENABLE_X64="1" if x64 else "0", **JAX_CACHE_ENV, **(extra_env or {}))
  try:
    p = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True,
                       timeout=timeout, env=env, cwd=str(TESTS.parent))
  except subprocess.TimeoutExpired as e:   # its message would repeat the whole script
    err = e.stderr.decode(errors="replace") if isinstance(e.stderr, bytes) else e.stderr
    pytest.fail(f"the {devices}-device subprocess ran past {timeout} s; stderr:\n"
                f"{(err or '')[-3000:]}")
  assert p.returncode == 0, p.stderr[-4000:]
  return json.loads(p.stdout.strip().splitlines()[-1])


def _run(body: str, *, x64: bool, devices: int = 4, timeout: int = 600,
         extra_env: dict | None = None) -> dict:
  """Runs `body` in a fresh Python with `devices` CPU devices; returns its last JSON line."""
  script = _HEADER.format(tests=str(TESTS), devices=devices, x64=x64) + textwrap.dedent(body)
  return _subprocess(script, x64=x64, devices=devices, timeout=timeout, extra_env=extra_env)


_PARTS = """
import traceback
results = {{}}
for name, x64, body in {parts!r}:
  # Each check in its own namespace, with its own `out`, under its own x64 setting (JAX
  # reads the flag at trace time); an exception is that check's result, not the others'.
  jax.config.update("jax_enable_x64", x64)
  got = {{}}
  try:
    assert jax.config.jax_enable_x64 == x64
    exec(compile(body, name, "exec"), dict(globals(), out=lambda **kw: got.update(kw)))
    results[name] = got
  except BaseException:
    results[name] = {{"error": traceback.format_exc()[-4000:]}}
print(json.dumps(results))
"""


def _run_parts(parts: list[tuple[str, bool, str]], *, devices: int = 4,
               timeout: int = 1800) -> dict:
  """Runs several bodies, (name, x64, body) in this order, in ONE fresh Python with
  `devices` CPU devices; returns {name: what its `out(...)` got, or {"error": traceback}}."""
  x64 = parts[0][1]
  script = (_HEADER.format(tests=str(TESTS), devices=devices, x64=x64)
            + _PARTS.format(parts=[(n, x, textwrap.dedent(b)) for n, x, b in parts]))
  return _subprocess(script, x64=x64, devices=devices, timeout=timeout)


# ----------------------------------------------------------------------------- seeds

SEEDS_BODY = """
cfg = GOAL_SAC
sharded = T.train(cfg, seeds=8)                                       # 4 devices, 2 seeds each
single = T.train(dataclasses.replace(cfg, shard_seeds=False), seeds=8)
alpha = sharded.state.sac.log_alpha
layout = T.validate(cfg, seeds=6)                                    # 6 % 4 != 0
keys = ("q_loss", "policy_loss", "alpha_loss", "q_mean", "entropy", "train_env_reward")
pa, pb = (jax.tree.leaves(jax.device_get(r.policy_params)) for r in (sharded, single))
out(spec=list(alpha.sharding.spec), devices=len(alpha.sharding.device_set),
    shard_shapes=sorted({tuple(s.data.shape) for s in alpha.addressable_shards}),
    plain_sharding=type(single.state.sac.log_alpha.sharding).__name__,
    metrics={k: [[m[k + "_per_seed"] for m in r.metrics] for r in (sharded, single)]
             for k in keys},
    eval=[np.asarray(r.eval_returns).tolist() for r in (sharded, single)],
    param_absdiff=max(float(np.max(np.abs(np.asarray(a) - np.asarray(b)))) for a, b in zip(pa, pb)),
    fallback_mode=layout.mode, fallback_note=layout.note)
"""


def test_seed_sharding_over_four_devices_matches_one_device(four_devices):
  r = _part(four_devices, "seeds")
  # 8 seeds really are split 2 per device over 4 devices; the reference is one device.
  assert r["spec"] == ["seeds"] and r["devices"] == 4, r["spec"]
  assert r["shard_shapes"] == [[2]]
  assert r["plain_sharding"] == "SingleDeviceSharding"
  for k, (sharded, single) in r["metrics"].items():
    sharded, single = np.asarray(sharded), np.asarray(single)
    assert sharded.shape == (2, 8) and np.all(np.isfinite(sharded)), k
    # Measured up to 9.7e-8 relative (train_env_reward; the losses 3e-9 to 5e-8): rounding
    # of a 2-seed vs an 8-seed batched program.
    np.testing.assert_allclose(sharded, single, rtol=1e-6, atol=1e-9, err_msg=k)
  assert len(set(np.round(r["metrics"]["q_loss"][0][-1], 6))) == 8   # seeds differ
  # Episode returns: measured 5.7e-6 absolute on returns up to 39 (float32 env rewards).
  np.testing.assert_allclose(r["eval"][0], r["eval"][1], rtol=1e-6, atol=1e-9)
  assert r["param_absdiff"] < 1e-6                                   # measured 1.2e-7
  # 6 seeds cannot split over 4 devices: one device, with a note saying why.
  assert r["fallback_mode"] == "single"
  assert "seeds (6) is not a multiple of the 4 devices" in r["fallback_note"]


HLO_BODY = """
import re
cfg = GOAL_SAC
env = rollout.make_env(cfg.env)
o, a = rollout.obs_size(env), rollout.action_size(env)
imit = algorithms.make_reward("sac", cfg, o, a)
layout = T.validate(cfg, seeds=8)
pipe = layout.pipeline(cfg, env, env, imit, build=offpolicy.make_train)
experts = layout.replicate(demos_lib.load_expert(cfg, o, a).transitions)
keys, _ = T.seed_keys(0, 8)
state = jax.eval_shape(pipe.init, keys, experts)   # lowering needs shapes only
hlo = pipe.chunk.lower(state, experts).compile(compiler_options=OPT0).as_text()
ops = r"(all-gather|all-reduce|all-to-all|collective-permute|reduce-scatter)(-start)?\\("
collectives = []
for line in hlo.splitlines():
  m = re.search(ops, line)
  if m and " = " in line:
    result = line[line.index(" = ") + 3:m.start()]       # the result shape(s)
    collectives.append([m.group(1), re.findall(r"\\[([\\d,]*)\\]", result)])
out(mode=layout.mode, collectives=collectives)
"""


def test_seed_sharded_chunk_moves_only_the_metrics_between_devices(four_devices):
  """GSPMD keeps every seed on its device: the compiled chunk's only collectives are
  the all-gathers of the [8] per-seed metrics that the host reads."""
  r = _part(four_devices, "hlo")
  assert r["mode"] == "seeds"
  assert len(r["collectives"]) >= 10, r["collectives"]     # one per metric (12 for SAC)
  assert all(kind == "all-gather" and shapes and set(shapes) == {"8"}
             for kind, shapes in r["collectives"]), r["collectives"]


# ----------------------------------------------------------------------------- envs

ONE_DEVICE_BODY = """
cfg = tiny(None, total_steps=456, log_every=100, eval_every=100)
one = jax.devices()[:1]
sharded = T.train(dataclasses.replace(cfg, shard_envs=True), seeds=2, devices=one)
plain = T.train(cfg, seeds=2, devices=one)
pa, pb = (jax.tree.leaves(jax.device_get(r.policy_params)) for r in (sharded, plain))
ms = lambda r: {k: v for m in r.metrics for k, v in m.items() if k.endswith("_per_seed")}
mesh = sharded.state.sac.log_alpha.sharding.mesh
out(mesh=[list(mesh.axis_names), mesh.size],
    replay_shape=list(sharded.state.replay.data.observation.shape),
    metrics_equal=ms(sharded) == ms(plain), n_metrics=len(ms(plain)),
    params_equal=all(np.array_equal(a, b) for a, b in zip(pa, pb)),
    eval=[np.asarray(r.eval_returns).tolist() for r in (sharded, plain)])
"""


@pytest.mark.slow  # 95 s on the 2-core CPU; CI keeps the 4-device seed-sharding check
def test_env_sharding_on_one_device_is_the_plain_program_bitwise():
  r = _run(ONE_DEVICE_BODY, x64=False)
  assert r["mesh"] == [["envs"], 1]
  assert r["replay_shape"] == [2, 1, 10_000, 4]      # [S, n, buffer_size / n, O]
  assert r["n_metrics"] >= 12 and r["metrics_equal"]  # float32, bitwise
  assert r["params_equal"]
  assert r["eval"][0] == r["eval"][1]


FOUR_DEVICE_BODY = """
cfg = tiny(DEMOS, total_steps=456, log_every=100, eval_every=100, shard_envs=True,
           reward=dataclasses.replace(tiny().reward, replace_atoms=True))
env = rollout.make_env(cfg.env)
o, a = rollout.obs_size(env), rollout.action_size(env)
expert = demos_lib.load_expert(cfg, o, a).transitions
imit = algorithms.make_reward(cfg.algo, cfg, o, a)
layout = T.validate(cfg, seeds=2)
assert layout.mode == "envs" and layout.num_devices == 4
pipe = layout.pipeline(cfg, env, env, imit, build=offpolicy.make_train)
experts = layout.replicate(expert)
keys, eval_keys = T.seed_keys(0, 2)
state = pipe.init(keys, experts)
metrics = []
for _ in range(2):
  state, m = pipe.chunk(state, experts)
  metrics.append(m)
returns = np.asarray(pipe.evaluate(state, eval_keys))

# Reference: the same 4-shard program on ONE device, the shard axis vmapped with the
# axis name bound, so pmean / all_gather / axis_index act over the vmapped axis.
local = offpolicy.make_train(cfg, env, env, imit, axis_name="envs", axis_size=4)
emu_init = jax.jit(jax.vmap(jax.vmap(local.init, in_axes=(0, None)), in_axes=(None, None),
                            axis_name="envs", axis_size=4))
emu_chunk = jax.jit(jax.vmap(jax.vmap(local.chunk, in_axes=(0, None)), in_axes=(0, None),
                             axis_name="envs"))
emu = emu_init(keys, expert)
emu_metrics = []
for _ in range(2):
  emu, m = emu_chunk(emu, expert)
  emu_metrics.append(jax.device_get(m))

def diff(pairs):   # (max |a - b|, max |a - b| / |b| where |b| > 1e-2) over array pairs
  d_abs, d_rel = 0.0, 0.0
  for a, b in pairs:
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    d = np.abs(a - b)
    d_abs = max(d_abs, float(d.max()))
    big = np.abs(b) > 1e-2
    d_rel = max(d_rel, float((d[big] / np.abs(b[big])).max()) if big.any() else 0.0)
  return d_abs, d_rel

def glob_envs(x):    # emulated [4, S, E/4, ...] -> global [S, E, ...]
  x = np.swapaxes(np.asarray(x), 0, 1)
  return x.reshape((x.shape[0], -1) + x.shape[3:])

sac_leaves = jax.tree.leaves((state.sac, state.imitation))
emu_sac = jax.tree.leaves((emu.sac, emu.imitation))
# Replication: every device holds the same SAC/imitation state and metrics.
def same_on_devices(x):
  shards = [np.asarray(s.data) for s in x.addressable_shards]
  return len(shards) == 4 and all(np.array_equal(shards[0], s) for s in shards[1:])

result = dict(metric_keys=sorted(metrics[0]),
    metrics_finite=all(np.all(np.isfinite(np.asarray(v))) for m in metrics for v in m.values()),
    metrics=diff((m[k], em[k][d]) for m, em in zip(metrics, emu_metrics) for k in m
                 for d in range(4)),
    params=diff((x, y[d]) for x, y in zip(sac_leaves, emu_sac) for d in range(4)
                if jnp.issubdtype(x.dtype, jnp.floating)),
    obs=diff([(state.env_state.obs, glob_envs(emu.env_state.obs))]),
    replay=diff([(state.replay.data.observation, np.swapaxes(emu.replay.data.observation, 0, 1))]),
    replay_size=np.asarray(state.replay.size).tolist(),
    replicated=all(same_on_devices(x) for x in jax.tree.leaves(
        (state.sac, state.imitation, jax.random.key_data(state.key), state.env_steps, metrics))),
    env_spec=list(state.env_state.obs.sharding.spec), obs_shape=list(state.env_state.obs.shape),
    replay_shape=list(state.replay.data.observation.shape),
    disc_updates=offpolicy.make_sizes(cfg, imit.uses_updates).disc_updates_per_period, returns=returns.tolist(),
    shards_differ=bool(not np.array_equal(np.asarray(state.replay.data.observation)[:, 0],
                                          np.asarray(state.replay.data.observation)[:, 1])))
# A host copy put back into the layout (what resuming from a checkpoint does) gives
# the same shardings and the same next chunk as the live state.
host = jax.tree.map(lambda x: jax.random.wrap_key_data(np.asarray(jax.random.key_data(x)))
                    if jnp.issubdtype(x.dtype, jax.dtypes.prng_key) else np.asarray(x), state)
placed = layout.place_state(host)
same_shardings = all(a.sharding == b.sharding
                     for a, b in zip(jax.tree.leaves(placed), jax.tree.leaves(state)))
_, m_placed = pipe.chunk(placed, experts)
_, m_live = pipe.chunk(state, experts)
out(**result, placed_shardings=same_shardings,
    placed_equal=all(np.array_equal(m_placed[k], m_live[k]) for k in m_live))
"""


@pytest.mark.slow  # 123 s on the 2-core CPU; CI keeps the 4-device seed-sharding check
def test_env_sharding_on_four_devices_equals_vmapped_emulation(pendulum_demos):
  """SWIL (disc updates, replace_atoms) with 4 envs over 4 devices, 2 seeds."""
  r = _run(FOUR_DEVICE_BODY.replace("DEMOS", repr(pendulum_demos)), x64=True)
  assert r["env_spec"] == [None, "envs"] and r["obs_shape"] == [2, 4, 4]
  assert r["replay_shape"] == [2, 4, 2500, 4]        # one 2500-slot ring per device
  # 256 prefill + 200 training env steps over 4 devices: 114 transitions per shard.
  assert r["replay_size"] == [[114] * 4] * 2
  assert r["shards_differ"]                          # each device has its own envs / keys
  assert r["disc_updates"] >= 1 and "disc_loss" in r["metric_keys"]
  assert r["metrics_finite"] and np.all(np.isfinite(r["returns"]))
  assert r["replicated"]                             # bitwise identical on all 4 devices
  assert r["placed_shardings"] and r["placed_equal"]
  # Equal to float32 rounding: flax keeps params in float32 even under x64, and the
  # per-device and vmapped programs round those differently (SAC alone, with params cast
  # to float64, agrees to 1e-15). Measured: params 6e-7 absolute (4e-5 relative for
  # params near 1e-2), metrics 2e-7 relative, env obs and replay 6e-8 absolute; a
  # layout bug (wrong shard, key, axis or order) moves these by orders of magnitude.
  for group in ("metrics", "params", "obs", "replay"):
    assert r[group][0] < 1e-5, (group, r[group])        # absolute
  assert r["metrics"][1] < 1e-5, r["metrics"]           # relative (metrics are O(0.1-10))


LEARNS_BODY = """
cfg = tiny(None, total_steps=2756, shard_envs=True)
r = T.train(cfg, seeds=1)
out(returns=[m["eval_return_mean"] for m in r.metrics], mesh=r.state.sac.log_alpha.sharding.mesh.size,
    q_loss=[m["q_loss"] for m in r.metrics])
"""


@pytest.mark.slow  # minutes; CI keeps the equivalence tests (CI ran 1114 s with it in)
def test_env_sharded_sac_learns_pendulum():
  """4 envs on 4 devices (1 each), batch 64 = 4 x 16: the pmean'd SAC still learns."""
  r = _run(LEARNS_BODY, x64=False)
  assert r["mesh"] == 4
  first, last = r["returns"][0], r["returns"][-1]
  # The unsharded run (tests/test_train.py): ~60 after 500 steps, 200 (the cap) by 2.7k.
  assert last >= 150 and last > first + 50, r["returns"]


# ----------------------------------------------------------------------------- update hooks

HOOKS_BODY = """
from swil_jax import sac as sac_lib
from swil_jax.rewards import projection
from swil_jax.config import DiscConfig, SACConfig
from swil_jax.types import Transition
mesh = sharding.make_mesh("envs")
split, rep = jax.sharding.NamedSharding(mesh, P("envs")), jax.sharding.NamedSharding(mesh, P())
rng = np.random.default_rng(0)

# Discriminator, bce loss, spectral norm, no gradient penalty: a batch mean, so the
# pmean'd step on 4 x 8 samples is the step on the 32 concatenated samples.
dcfg = DiscConfig(hidden=(16, 16), num_slices=3, loss="bce", spectral_norm=True)
nets = projection.make_nets(dcfg)
f64 = lambda tree: jax.tree.map(lambda x: x.astype(jnp.float64) if x.dtype == jnp.float32 else x,
                                tree)   # flax keeps float32 params even with x64 on
dstate = f64(projection.init(nets, jax.random.key(0), 5))
xp, xe = rng.normal(size=(32, 5)), rng.normal(1.0, 1.0, size=(32, 5))
def dstep(s, xp, xe, key):
  return projection.update(nets, s, xp, xe, key, dcfg, axis_name="envs")
sm = opt0_jit(jax.shard_map(dstep, mesh=mesh, in_specs=(P(), P("envs"), P("envs"), P()),
                           out_specs=(P(), P()), check_vma=False))
key = jax.random.key(1)
got, gm = sm(jax.device_put(dstate, rep), jax.device_put(xp, split), jax.device_put(xe, split),
             jax.device_put(key, rep))
ref, rm = opt0_jit(lambda s, a, b, k: projection.update(nets, s, a, b, k, dcfg))(dstate, xp, xe, key)
# disc_sw2 is a sorted (not per-sample) statistic: its pmean is the mean of the
# per-device values, not the concatenated batch's; the loss and GP are batch means.
del gm["disc_sw2"], rm["disc_sw2"]
d_rel = max(float(np.max(np.abs(np.asarray(a) - np.asarray(b)) / (np.abs(np.asarray(b)) + 1e-12)))
            for a, b in zip(jax.tree.leaves((got, gm)), jax.tree.leaves((ref, rm))))
moved = max(float(np.max(np.abs(np.asarray(a) - np.asarray(b))))
            for a, b in zip(jax.tree.leaves(got.variables["params"]),
                            jax.tree.leaves(dstate.variables["params"])))
# Each device alone (its 8 samples) takes a different step: the pmean matters.
alone, _ = opt0_jit(lambda s, a, b, k: projection.update(nets, s, a, b, k, dcfg))(
    dstate, xp[:8], xe[:8], key)
alone_diff = max(float(np.max(np.abs(np.asarray(a) - np.asarray(b))))
                 for a, b in zip(jax.tree.leaves(alone.variables["params"]),
                                 jax.tree.leaves(ref.variables["params"])))

# SAC: 4 devices holding the same batch and key take exactly the plain step (a mean of
# 4 equal gradients and metrics); with different batches they stay identical.
scfg = SACConfig(policy_hidden=(16,), q_hidden=(16,))
snets = sac_lib.make_networks(3, 2, scfg)
sstate = f64(sac_lib.init(snets, jax.random.key(2), scfg))
def batch(n):
  return Transition(observation=rng.normal(size=(n, 3)), action=rng.uniform(-1, 1, (n, 2)),
                    reward=rng.normal(size=(n,)), next_observation=rng.normal(size=(n, 3)),
                    termination=(rng.uniform(size=(n,)) < 0.2).astype(float),
                    truncation=np.zeros((n,)))
b8 = batch(8)
tiled = jax.tree.map(lambda x: np.concatenate([x] * 4), b8)
def sstep(s, b, key):
  return sac_lib.update(snets, s, b, key, scfg, axis_name="envs")
ssm = opt0_jit(jax.shard_map(sstep, mesh=mesh, in_specs=(P(), P("envs"), P()),
                            out_specs=(P(), P()), check_vma=False))
k = jax.random.key(3)
sgot, sgm = ssm(jax.device_put(sstate, rep), jax.device_put(tiled, split), jax.device_put(k, rep))
sref, srm = opt0_jit(lambda s, b, key: sac_lib.update(snets, s, b, key, scfg))(sstate, b8, k)
s_rel = max(float(np.max(np.abs(np.asarray(a) - np.asarray(b)) / (np.abs(np.asarray(b)) + 1e-12)))
            for a, b in zip(jax.tree.leaves((sgot, sgm)), jax.tree.leaves((sref, srm))))
sdiff, _ = ssm(jax.device_put(sstate, rep), jax.device_put(batch(32), split), jax.device_put(k, rep))
replicated = all(len({np.asarray(s.data).tobytes() for s in x.addressable_shards}) == 1
                 for x in jax.tree.leaves(sdiff))
out(d_rel=d_rel, moved=moved, alone_diff=alone_diff, s_rel=s_rel, replicated=replicated,
    metric_keys=sorted(sgm))
"""


def test_update_hooks_average_gradients_over_the_axis(four_devices):
  r = _part(four_devices, "hooks")
  assert r["moved"] > 1e-5                      # the step did something
  assert r["alone_diff"] > 1e-6                 # one device's batch alone is another step
  assert r["d_rel"] < 1e-10, r["d_rel"]         # == the concatenated-batch step (measured ~1e-15)
  assert r["s_rel"] < 1e-10, r["s_rel"]         # mean (not sum) of identical grads and metrics
  assert r["replicated"]
  assert "q_loss" in r["metric_keys"]


# ----------------------------------------------------------------------------- one subprocess

@pytest.fixture(scope="module")
def four_devices() -> dict:
  """The default suite's 4-device checks in one subprocess (one Python + JAX start, one
  env build; about the cost of the seed check alone): the x64 ones first, then the
  float32 HLO check (x64 switched off before it is traced, as JAX_ENABLE_X64=0 would)."""
  return _run_parts([("seeds", True, SEEDS_BODY), ("hooks", True, HOOKS_BODY),
                     ("hlo", False, HLO_BODY)])


def _part(results: dict, name: str) -> dict:
  r = results[name]
  assert "error" not in r, f"the {name!r} check raised in the subprocess:\n{r.get('error')}"
  return r


# ----------------------------------------------------------------------------- hosts

def test_distributed_env_vars_must_come_together():
  from swil_jax import sharding
  assert not sharding.distributed_requested({})
  assert sharding.distributed_requested({"JAX_COORDINATOR_ADDRESS": "h:1234",
                                         "JAX_NUM_PROCESSES": "2", "JAX_PROCESS_ID": "0"})
  with pytest.raises(ValueError, match="JAX_PROCESS_ID set but JAX_COORDINATOR_ADDRESS, "
                                       "JAX_NUM_PROCESSES missing"):
    sharding.distributed_requested({"JAX_PROCESS_ID": "1"})


def _cli(*args, env):
  base = {"JAX_PLATFORMS": "cpu", "PATH": os.environ.get("PATH", "")}
  p = subprocess.run([sys.executable, "-m", "swil_jax.train", *args], capture_output=True,
                     text=True, timeout=120, env={**base, **env}, cwd=str(TESTS.parent))
  return p.returncode, p.stderr


@pytest.mark.parametrize("env, message", [
    ({"JAX_NUM_PROCESSES": "2"}, "JAX_NUM_PROCESSES set but JAX_COORDINATOR_ADDRESS, "
                                 "JAX_PROCESS_ID missing"),
    ({"JAX_COORDINATOR_ADDRESS": "localhost:1", "JAX_NUM_PROCESSES": "2", "JAX_PROCESS_ID": "2"},
     "JAX_PROCESS_ID (2) must be in [0, JAX_NUM_PROCESSES=2)"),
    ({"JAX_COORDINATOR_ADDRESS": "localhost:1", "JAX_NUM_PROCESSES": "two",
      "JAX_PROCESS_ID": "0"}, "must be integers"),
])
def test_cli_rejects_a_broken_multiprocess_environment(env, message, monkeypatch, capsys):
  """In this process: the CLI checks the JAX_* variables first, before jax.distributed or
  anything else is started, so nothing here needs a fresh process."""
  from swil_jax import cli
  for k in ("JAX_COORDINATOR_ADDRESS", "JAX_NUM_PROCESSES", "JAX_PROCESS_ID"):
    monkeypatch.delenv(k, raising=False)
  for k, v in env.items():
    monkeypatch.setenv(k, v)
  with pytest.raises(SystemExit) as e:
    cli.main(["--env", "inverted_pendulum", "--algo", "sac"])
  err = capsys.readouterr().err
  assert e.value.code == 2 and message in err, err


def test_cli_distributed_without_a_cluster_says_what_to_set():
  rc, err = _cli("--distributed", "--env", "inverted_pendulum", "--algo", "sac", env={})
  assert rc == 2 and "JAX found no cluster" in err and "JAX_COORDINATOR_ADDRESS" in err, err


TWO_PROCESS_BODY = """
import hashlib
assert jax.process_count() == (2 if MULTI else 1) and len(jax.devices()) == 4
cfg = tiny(None, total_steps=456, log_every=100, eval_every=100)
r = T.train(cfg, seeds=4)                        # one seed per global device
params = b"".join(np.asarray(x).tobytes() for x in jax.tree.leaves(r.policy_params))
out(process=jax.process_index(), q_loss=[m["q_loss_per_seed"] for m in r.metrics],
    eval=np.asarray(r.eval_returns).tolist(), params=hashlib.md5(params).hexdigest())
"""


@pytest.mark.skipif(not os.environ.get("SWIL_MULTIPROCESS_TEST"),
                    reason="1.5-4 min on 2 CPU cores (2 processes x 2 CPU devices over gloo); "
                           "set SWIL_MULTIPROCESS_TEST=1 to run")
def test_two_processes_of_two_devices_equal_one_process_of_four():
  """jax.distributed over localhost: the seed layout spans both processes' devices, and
  each device runs the same one-seed program as in one 4-device process, so the numbers
  are bitwise those of the one-process run, on both processes."""
  with socket.socket() as sock:
    sock.bind(("localhost", 0))
    port = sock.getsockname()[1]
  with ThreadPoolExecutor(2) as pool:
    procs = [pool.submit(_run, TWO_PROCESS_BODY, x64=False, devices=2, timeout=900,
                         extra_env={"JAX_COORDINATOR_ADDRESS": f"localhost:{port}",
                                    "JAX_NUM_PROCESSES": "2", "JAX_PROCESS_ID": str(pid)})
             for pid in range(2)]
    results = [p.result() for p in procs]
  single = _run(TWO_PROCESS_BODY, x64=False, devices=4)
  assert [r["process"] for r in results] == [0, 1]
  for r in results:
    assert r["q_loss"] == single["q_loss"] and r["eval"] == single["eval"]
    assert r["params"] == single["params"]
  assert len({round(x, 6) for x in single["q_loss"][-1]}) == 4

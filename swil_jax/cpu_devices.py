"""The CPU's cores as XLA host devices, one thread each, for seed-sharded programs.

On a CPU, XLA runs a program on one host device and splits each matmul over the cores
with Eigen's thread pool. The learner's matmuls are small (a batch of 256 through 64- or
256-wide layers, thousands of them in sequence), and on this project's 2-core machine that
split costs about what it gains. With the cores as N host devices, each running its ops on
one thread (`--xla_force_host_platform_device_count=N --xla_cpu_multi_thread_eigen=false`),
the seed layout of swil_jax/sharding.py gives each core runs / N of the vmapped runs, and
the cores work in parallel with no synchronisation inside a step: the hopper imitation
check (6 runs) ran ~2x faster per chunk that way (experiments/results/
bench_check_commits_hopper_cpu.json). Each run is the same computation as on one device;
the numbers differ by float rounding (another batch size per device, another matmul
blocking), not bitwise.

XLA reads XLA_FLAGS once, when jax's CPU backend starts: `split_cores` must run before the
first jax computation or device query of the process.
"""
import os

DEVICE_COUNT_FLAG = "--xla_force_host_platform_device_count"
ONE_THREAD_FLAG = "--xla_cpu_multi_thread_eigen=false"


def cores() -> int:
  """The cores this process may run on (its CPU affinity where the OS reports one)."""
  try:
    return len(os.sched_getaffinity(0))
  except AttributeError:   # not Linux
    return os.cpu_count() or 1


def devices_for(runs: int, cores: int) -> int:
  """The largest device count n <= cores that divides `runs` (the seed layout splits the
  runs evenly); 1 when runs or cores is below 2."""
  if runs < 1 or cores < 1:
    raise ValueError(f"runs and cores must be >= 1, got runs={runs}, cores={cores}")
  return max(n for n in range(1, min(runs, cores) + 1) if runs % n == 0)


def split_cores(n: int) -> bool:
  """Sets XLA_FLAGS so that the host platform has `n` devices of one thread each.

  Returns True if it set them; False, changing nothing, when n < 2, when XLA_FLAGS already
  names a host device count (the caller's own choice), or when jax's backends have already
  started (the flags would be ignored).
  """
  if n < 2:
    return False
  flags = os.environ.get("XLA_FLAGS", "")
  if DEVICE_COUNT_FLAG in flags:
    return False
  from jax._src import xla_bridge   # the one place that knows whether a backend started
  if xla_bridge.backends_are_initialized():
    return False
  os.environ["XLA_FLAGS"] = f"{flags} {DEVICE_COUNT_FLAG}={n} {ONE_THREAD_FLAG}".strip()
  return True


def use(n: int, runs: int) -> None:
  """n host devices of one thread each for a program of `runs` vmapped runs, set before
  jax's backend starts; ValueError (before anything compiles) when n < 1, when n does not
  divide the runs (the seed layout splits them evenly), or when the process already has
  another device count (jax started, or XLA_FLAGS names one)."""
  if n < 1 or runs % n:
    raise ValueError(f"--cpu-devices {n} must be >= 1 and divide the runs (seeds x arms = "
                     f"{runs})")
  if not split_cores(n) and n > 1:
    import jax   # started already, or XLA_FLAGS names a count: fine where it is n
    if jax.device_count() != n:
      raise ValueError(f"--cpu-devices {n}: this process already has {jax.device_count()} "
                       f"device(s) (jax started, or XLA_FLAGS sets {DEVICE_COUNT_FLAG})")

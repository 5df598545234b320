"""Known-harmless third-party noise is filtered at import swil_jax, and nothing else is
(swil_jax/thirdparty_noise.py)."""
import importlib.util
import os
import subprocess
import sys

from swil_jax import thirdparty_noise

WARP_LINES = ("Failed to import warp: No module named 'warp'",
              "Failed to import mujoco_warp: No module named 'warp'")
BRAX_TEXT = "not actively being maintained"
WARP_ABSENT = importlib.util.find_spec("warp") is None


def _python(*args: str, noise: bool = False, timeout: int = 300) -> subprocess.CompletedProcess:
  env = dict(os.environ, JAX_PLATFORMS="cpu")
  env.pop(thirdparty_noise.OPT_OUT, None)
  if noise:
    env[thirdparty_noise.OPT_OUT] = "1"
  return subprocess.run([sys.executable, *args], capture_output=True, text=True, env=env,
                        timeout=timeout)


def test_train_help_prints_no_warp_lines():
  p = _python("-m", "swil_jax.train", "--help")
  assert p.returncode == 0 and p.stdout.startswith("usage: python -m swil_jax.train"), p.stderr
  for text in ("Failed to import", "warp"):
    assert text not in p.stdout and text not in p.stderr, (p.stdout[:500], p.stderr)
  if WARP_ABSENT:   # the lines this filters are real: with the filter off they are printed
    p = _python("-m", "swil_jax.train", "--help", noise=True)
    assert p.returncode == 0 and all(line in p.stdout for line in WARP_LINES), p.stdout[:500]


# An env build (brax.io.mjcf warns), then warnings that must still show.
_ENV_BUILD = """
import warnings
import swil_jax
from brax import envs
envs.get_environment("inverted_pendulum", backend="positional")
warnings.warn_explicit("another brax warning", UserWarning, "mjcf.py", 1, module="brax.io.mjcf")
warnings.warn("a genuine warning of ours", UserWarning)
print("built", flush=True)
"""


def test_env_build_hides_braxs_maintenance_warning_but_not_other_warnings():
  p = _python("-c", _ENV_BUILD)
  assert p.returncode == 0 and p.stdout.splitlines() == ["built"], (p.stdout, p.stderr[-3000:])
  assert BRAX_TEXT not in p.stderr, p.stderr[-3000:]
  assert "UserWarning: another brax warning" in p.stderr
  assert "UserWarning: a genuine warning of ours" in p.stderr
  p = _python("-c", _ENV_BUILD, noise=True)
  assert BRAX_TEXT in p.stderr, p.stderr[-3000:]


def test_only_the_two_known_warp_lines_count_as_noise():
  for line in WARP_LINES:
    assert thirdparty_noise.is_warp_noise(line) and thirdparty_noise.is_warp_noise(line + "\n")
  for line in ("Failed to import warp: libcuda.so.1: cannot open shared object file",
               "Failed to import mujoco_warp: No module named 'warp_extra'",
               "Warp 1.9.0 initialized", "x " + WARP_LINES[0]):
    assert not thirdparty_noise.is_warp_noise(line), line


def test_the_quiet_loader_writes_back_every_other_line(tmp_path, capsys):
  src = tmp_path / "noisy.py"
  src.write_text("print('before')\n" + "".join(f"print({line!r})\n" for line in WARP_LINES)
                 + "print('Failed to import warp: RuntimeError: no CUDA driver')\nX = 1\n")
  spec = importlib.util.spec_from_file_location("noisy_for_test", src)
  spec.loader = thirdparty_noise._QuietLoader(spec.loader)
  module = importlib.util.module_from_spec(spec)
  spec.loader.exec_module(module)
  assert module.X == 1
  assert capsys.readouterr().out == ("before\n"
                                     "Failed to import warp: RuntimeError: no CUDA driver\n")


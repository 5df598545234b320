"""Known-harmless third-party noise, filtered when `swil_jax` is imported.

Exactly two things, each matched by its text and its source:

- `mujoco.mjx.warp` (imported by `mujoco.mjx`, hence by brax) `print`s to stdout, at
  import, "Failed to import warp: No module named 'warp'" and "Failed to import
  mujoco_warp: No module named 'warp'" when NVIDIA Warp is not installed. swil_jax never
  uses MJX's Warp backend. A finder on `sys.meta_path` runs that one module's import with
  stdout captured and writes back every line but those two (a Warp that is installed but
  fails, e.g. without a driver, prints another reason, which still shows).
- `brax.io.mjcf` warns at every env build: UserWarning "Brax System, piplines and
  environments are not actively being maintained. Please see MJX ...". An "ignore" filter
  for that message from that module only.

Anything else those modules print or warn still shows. SWIL_JAX_THIRD_PARTY_NOISE=1 in
the environment turns the filtering off.
"""
import contextlib
import importlib.abc
import io
import os
import re
import sys
import warnings

WARP_MODULE = "mujoco.mjx.warp"
# The two lines mujoco.mjx.warp prints when the `warp` package is absent.
WARP_LINE = re.compile(r"Failed to import (warp|mujoco_warp): No module named 'warp(\.[\w.]+)?'")
BRAX_MODULE = r"brax\.io\.mjcf"
BRAX_MESSAGE = "Brax System, piplines and environments are not actively being maintained"
OPT_OUT = "SWIL_JAX_THIRD_PARTY_NOISE"


def is_warp_noise(line: str) -> bool:
  """True for exactly the two lines mujoco.mjx.warp prints without the warp package."""
  return WARP_LINE.fullmatch(line.rstrip("\n")) is not None


class _QuietLoader:
  """Runs the wrapped loader's exec_module with stdout captured, then writes back the rest."""

  def __init__(self, loader):
    self._loader = loader

  def __getattr__(self, name):   # get_resource_reader, is_package, ...: the real loader's
    return getattr(self._loader, name)

  def create_module(self, spec):
    return self._loader.create_module(spec)

  def exec_module(self, module):
    buf = io.StringIO()
    try:
      with contextlib.redirect_stdout(buf):
        self._loader.exec_module(module)
    finally:
      kept = "".join(line for line in buf.getvalue().splitlines(keepends=True)
                     if not is_warp_noise(line))
      if kept:
        sys.stdout.write(kept)


class _QuietWarpFinder(importlib.abc.MetaPathFinder):
  """Finds `mujoco.mjx.warp` through the other finders and wraps its loader; once."""

  def find_spec(self, fullname, path, target=None):
    if fullname != WARP_MODULE:
      return None
    _remove_finder()
    for finder in sys.meta_path:
      find = getattr(finder, "find_spec", None)
      spec = find(fullname, path, target) if find is not None else None
      if spec is not None:
        break
    else:
      return None
    if spec.loader is not None and hasattr(spec.loader, "exec_module"):
      spec.loader = _QuietLoader(spec.loader)
    return spec


def _remove_finder() -> None:
  sys.meta_path[:] = [f for f in sys.meta_path if not isinstance(f, _QuietWarpFinder)]


def install() -> None:
  """Installs both filters (idempotent); does nothing under SWIL_JAX_THIRD_PARTY_NOISE=1."""
  if os.environ.get(OPT_OUT, "") not in ("", "0"):
    return
  warnings.filterwarnings("ignore", message=re.escape(BRAX_MESSAGE), category=UserWarning,
                          module=BRAX_MODULE + "$")
  if WARP_MODULE not in sys.modules and not any(
      isinstance(f, _QuietWarpFinder) for f in sys.meta_path):
    sys.meta_path.insert(0, _QuietWarpFinder())

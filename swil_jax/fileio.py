"""Files written whole or not at all, and the layout of a saved policy.

A bottom-layer module (it imports nothing of swil_jax): run directories
(swil_jax/runlog.py), demo directories (swil_jax/demos.py), expert policies
(swil_jax/brax_compat.py) and the experiments' JSON results all write through
`atomic_write`.
"""
import contextlib
import json
import os
import pathlib
import tempfile
from typing import Any, BinaryIO, Callable, Union

PathLike = Union[str, os.PathLike]

# A saved policy (swil_jax/policy.py for a run's SAC policy, swil_jax/brax_compat.py for
# a Brax-trained expert): `policy.json` describes the networks, `policy/` is the orbax
# StandardCheckpointer save of the parameters.
POLICY_JSON = "policy.json"
POLICY_DIR = "policy"


def atomic_write(path: PathLike, data: Union[str, bytes, Callable[[BinaryIO], None]]) -> None:
  """Writes `path` whole or not at all: a temporary file, fsync, `os.replace`.

  The temporary file (`.<name>.<random>.tmp` in the same directory) is removed on any
  error, leaving `path` as it was. The file gets mode 0o644 (not mkstemp's 0o600).

  Args:
    path: the file to (over)write; its directory must exist.
    data: the text (UTF-8), the bytes, or a function that writes to the binary file.
  """
  path = pathlib.Path(path)
  fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
  try:
    with os.fdopen(fd, "wb") as f:
      if callable(data):
        data(f)
      else:
        f.write(data.encode() if isinstance(data, str) else data)
      f.flush()
      os.fsync(f.fileno())
    os.chmod(tmp, 0o644)
    os.replace(tmp, path)
  except BaseException:
    with contextlib.suppress(OSError):
      os.unlink(tmp)
    raise


def write_json_atomic(path: PathLike, obj: Any) -> None:
  """`obj` as indented JSON (no NaN/inf: ValueError) plus a newline, atomically."""
  atomic_write(path, json.dumps(obj, indent=2, allow_nan=False) + "\n")


def restore_policy_checkpoint(directory: PathLike, abstract: Any) -> Any:
  """Restores `directory/policy/` against `abstract` (a tree of ShapeDtypeStructs)."""
  import orbax.checkpoint as ocp  # here: orbax is slow to import
  with ocp.StandardCheckpointer() as ckpt:
    return ckpt.restore((pathlib.Path(directory) / POLICY_DIR).resolve(), abstract)

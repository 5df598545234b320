"""One trainer per run directory: an flock on `<run dir>/.swil_jax.lock` held for the run.

`swil_jax.train.train` holds a `RunLock` while it runs. Before anything else touches the
run directory (and before the env build or any compile) it takes an exclusive, non-blocking
`fcntl.flock` on the lock file and writes its pid and host into it; a second trainer on the
same directory finds the lock taken and is refused with `RunDirLocked`, naming the
directory and that pid, having touched nothing (the CLI exits 2, as for other config
errors).

The kernel drops an flock when the process holding it dies, so a run killed with SIGKILL
leaves a stale lock file that blocks nothing: `--resume` takes the lock again. A run that
ends (finished, stopped, failed) removes the file, and the directory too if this lock
created it and nothing else was written. Removing a lock file while others may have it
open is safe because `acquire` checks, once locked, that the file it locked is still the
one at that path, and starts over if not.

Over NFS, Linux maps flock to POSIX locks, so two hosts sharing the directory see each
other's lock. Where the filesystem has no locks at all, the run goes on unlocked, with a
warning.
"""
import errno
import fcntl
import os
import socket
import time
import warnings
from pathlib import Path
from typing import Optional, Union

LOCK_FILE = ".swil_jax.lock"


class RunDirLocked(FileExistsError):
  """Another live process holds the run directory's lock.

  A FileExistsError, as for the other refusals of a run directory (the CLI exits 2).

  Attributes:
    path: the run directory.
    pid: the holder's pid as its lock file records it (None if not yet written).
    host: the holder's host name as recorded (None if not recorded).
  """

  def __init__(self, message: str, *, path: Path, pid: Optional[int], host: Optional[str]):
    super().__init__(message)
    self.path, self.pid, self.host = path, pid, host


def _read_holder(fd: int) -> tuple[Optional[int], Optional[str]]:
  """(pid, host) from a lock file; the holder writes it right after locking, so wait a bit."""
  for _ in range(50):
    try:
      words = os.pread(fd, 256, 0).decode("utf-8", "replace").split()
    except OSError:
      return None, None
    if words:
      try:
        return int(words[0]), (words[1] if len(words) > 1 else None)
      except ValueError:
        return None, None
    time.sleep(0.002)
  return None, None


def check_unlocked(out_dir: Union[str, os.PathLike]) -> None:
  """Raises RunDirLocked if a live trainer holds `out_dir`'s lock; creates and writes
  nothing (the lock file, if any, is opened read-only and probed with a shared lock that
  is released at once), so a refused trainer leaves the directory as it was."""
  lock_path = Path(out_dir) / LOCK_FILE
  try:
    fd = os.open(lock_path, os.O_RDONLY | os.O_CLOEXEC)
  except OSError:   # no lock file (or no directory): nobody holds it
    return
  try:
    try:
      fcntl.flock(fd, fcntl.LOCK_SH | fcntl.LOCK_NB)
    except OSError as e:
      if e.errno in (errno.EWOULDBLOCK, errno.EAGAIN, errno.EACCES):
        pid, host = _read_holder(fd)
        raise RunDirLocked(_locked_message(Path(out_dir), pid, host), path=Path(out_dir),
                           pid=pid, host=host) from None
      return   # a file system without locks: RunLock.acquire warns about it
    fcntl.flock(fd, fcntl.LOCK_UN)
  finally:
    os.close(fd)


class RunLock:
  """Context manager; `acquire(out_dir)` inside it locks, leaving the context releases.

  Releasing closes the file (the kernel drops the lock) after removing the lock file and,
  if `acquire` created the run directory and it holds nothing else, the directory.
  """

  def __init__(self):
    self.path: Optional[Path] = None   # the run directory, once acquired
    self._fd: Optional[int] = None
    self._created_dir = False

  def __enter__(self) -> "RunLock":
    return self

  def __exit__(self, *exc) -> bool:
    self.release()
    return False

  @property
  def held(self) -> bool:
    return self._fd is not None

  def acquire(self, out_dir: Union[str, os.PathLike], *, resume: bool = False) -> None:
    """Locks `out_dir` for this process, or raises RunDirLocked.

    Does nothing where there is nothing to lock yet and the caller's own checks will
    refuse (out_dir is a file; `resume` of a directory that does not exist). Creates
    out_dir (with parents) otherwise: the lock file lives inside it.
    """
    if self._fd is not None:
      raise RuntimeError(f"RunLock already holds {self.path}")
    p = Path(out_dir)
    if (p.exists() and not p.is_dir()) or (resume and not p.exists()):
      return
    if not p.exists():
      p.mkdir(parents=True, exist_ok=True)
      self._created_dir = True
    lock_path = p / LOCK_FILE
    while True:
      fd = os.open(lock_path, os.O_RDWR | os.O_CREAT | os.O_CLOEXEC, 0o644)
      try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
      except OSError as e:
        if e.errno in (errno.EWOULDBLOCK, errno.EAGAIN, errno.EACCES):
          pid, host = _read_holder(fd)
          os.close(fd)
          self._created_dir = False
          raise RunDirLocked(_locked_message(p, pid, host), path=p, pid=pid, host=host) from None
        os.close(fd)
        if e.errno in (errno.ENOLCK, errno.EOPNOTSUPP, errno.ENOSYS, errno.EINVAL):
          warnings.warn(f"cannot lock run directory {p} ({e.strerror}): a second trainer "
                        "started on it would not be refused")
          self.path = p
          return
        raise
      try:   # the file locked must still be the one at that path (a releaser may remove it)
        a, b = os.stat(lock_path), os.fstat(fd)
        same = (a.st_dev, a.st_ino) == (b.st_dev, b.st_ino)
      except FileNotFoundError:
        same = False
      if same:
        break
      os.close(fd)
      if not p.is_dir():   # removed by a releaser that had created it
        p.mkdir(parents=True, exist_ok=True)
        self._created_dir = True
    os.ftruncate(fd, 0)
    os.pwrite(fd, f"{os.getpid()} {socket.gethostname()}\n".encode(), 0)
    self._fd, self.path = fd, p

  def release(self) -> None:
    fd, p = self._fd, self.path
    self._fd = self.path = None
    if fd is None:
      return
    try:
      try:
        os.unlink(p / LOCK_FILE)
      except FileNotFoundError:
        pass
      if self._created_dir:
        try:
          p.rmdir()   # only if empty: a run that wrote nothing leaves nothing
        except OSError:
          pass
    finally:
      self._created_dir = False
      os.close(fd)


def _locked_message(p: Path, pid: Optional[int], host: Optional[str]) -> str:
  if pid is None:
    who = "another process (its pid is not recorded yet)"
  elif pid == os.getpid() and host in (None, socket.gethostname()):
    who = f"this process (pid {pid}: a train() call on it is still running)"
  else:
    on = f" on host {host}" if host and host != socket.gethostname() else ""
    who = f"another trainer, pid {pid}{on}"
  return (f"run directory {p} is in use by {who}; wait for it to end or stop it (then "
          "continue with --resume), or choose another --out (nothing was touched)")

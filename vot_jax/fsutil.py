"""Atomic writes and cross-process locks that also hold on shared filesystems.

A result is written to a temporary file beside its target and renamed over
it, so a reader sees the old file or the new one, never half of one. A lock
is a file holding who owns it, hard-linked into place from a file already
written (atomic on local disks and on NFS), so it never exists without its
owner; its owner touches it every few seconds, so a lock whose owner died
(kill -9, a lost node) is recognised as stale and taken over.
"""

from __future__ import annotations

import contextlib
import json
import os
import socket
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any


def atomic_write_text(path: str | Path, text: str) -> Path:
  """Writes `text` to `path` so that no reader ever sees a partial file."""
  path = Path(path)
  path.parent.mkdir(parents=True, exist_ok=True)
  tmp = path.with_name(f".{path.name}.{socket.gethostname()}.{os.getpid()}.tmp")
  with open(tmp, "w") as f:
    f.write(text)
    f.flush()
    os.fsync(f.fileno())
  os.replace(tmp, path)
  return path


def atomic_write_json(path: str | Path, obj: Any) -> Path:
  return atomic_write_text(path, json.dumps(obj, indent=2, sort_keys=True) + "\n")


def read_json(path: str | Path) -> Any:
  """Reads a JSON file; a missing file is None, a corrupt one an error naming it."""
  path = Path(path)
  try:
    return json.loads(path.read_text())
  except FileNotFoundError:
    return None
  except json.JSONDecodeError as e:
    raise ValueError(f"{path}: not valid JSON ({e})") from e


class LockHeld(RuntimeError):
  """Another live process holds the lock."""


def _pid_alive(pid: int) -> bool:
  try:
    os.kill(pid, 0)
  except ProcessLookupError:
    return False
  except PermissionError:
    return True
  return True


class FileLock:
  """An exclusive lock on `path`, non-blocking: `acquire` returns False when
  a live owner holds it. Stale after `stale_after` seconds without a heartbeat
  (another host) or at once when its owner process is gone (this host)."""

  def __init__(self, path: str | Path, stale_after: float = 120.0, heartbeat: float = 10.0):
    self.path = Path(path)
    self.stale_after = stale_after
    self.heartbeat = heartbeat
    self._stop = threading.Event()
    self._thread: threading.Thread | None = None
    self._owner = {"host": socket.gethostname(), "pid": os.getpid()}

  def _is_stale(self) -> bool:
    try:
      text = self.path.read_text()
      age = time.time() - self.path.stat().st_mtime
    except FileNotFoundError:
      return True
    try:
      owner = json.loads(text)
    except json.JSONDecodeError:  # not written by acquire (corrupt, or an older version's)
      return age > self.stale_after
    if owner.get("host") == self._owner["host"]:
      return not _pid_alive(int(owner.get("pid", -1)))
    return age > self.stale_after

  def acquire(self) -> bool:
    self.path.parent.mkdir(parents=True, exist_ok=True)
    # Created empty and then written, a lock whose creator is killed in between would
    # name no owner and block its cell until it aged out (stale_after). Killed here, a
    # process leaves at most its claim, which nothing reads.
    owner = f"{self._owner['host']}.{self._owner['pid']}.{threading.get_ident()}"
    claim = self.path.with_name(f".{self.path.name}.{owner}")
    claim.write_text(json.dumps(self._owner))
    try:
      for _ in range(2):  # once more after breaking a stale lock
        try:
          os.link(claim, self.path)
        except FileExistsError:
          if not self._break_if_stale():
            return False
          continue
        self._stop.clear()
        self._thread = threading.Thread(target=self._beat, daemon=True)
        self._thread.start()
        return True
      return False
    finally:
      claim.unlink()

  def _break_if_stale(self) -> bool:
    """Removes a stale lock. Breakers take turns on a short-lived second lock
    and look again while holding it, so none removes a lock that another
    breaker has just taken."""
    guard = self.path.with_name(self.path.name + ".break")
    try:
      fd = os.open(guard, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
    except FileExistsError:
      with contextlib.suppress(FileNotFoundError):
        if time.time() - guard.stat().st_mtime > 30:  # its breaker died mid-break
          os.unlink(guard)
      return False
    try:
      os.close(fd)
      if not self._is_stale():
        return False
      with contextlib.suppress(FileNotFoundError):
        os.unlink(self.path)
      return True
    finally:
      os.unlink(guard)

  def _beat(self) -> None:
    while not self._stop.wait(self.heartbeat):
      with contextlib.suppress(FileNotFoundError):
        os.utime(self.path)

  def release(self) -> None:
    self._stop.set()
    if self._thread is not None:
      self._thread.join()
      self._thread = None
    with contextlib.suppress(FileNotFoundError):
      os.unlink(self.path)

  @contextlib.contextmanager
  def held(self, wait: bool = True, poll: float = 2.0) -> Iterator[None]:
    """Holds the lock for a block; waits for it, or raises LockHeld."""
    while not self.acquire():
      if not wait:
        raise LockHeld(f"{self.path}: held by another process")
      time.sleep(poll)
    try:
      yield
    finally:
      self.release()

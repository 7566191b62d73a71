"""Atomic writes and locks: what keeps concurrent sweeps from losing results."""

import json
import os
import random
import subprocess
import sys
import time

import pytest

from vot_jax import fsutil


def test_atomic_write_replaces_whole_file(tmp_path):
  path = tmp_path / "a" / "result.json"
  fsutil.atomic_write_json(path, {"pe": 1.5})
  fsutil.atomic_write_json(path, {"pe": 2.5})
  assert fsutil.read_json(path) == {"pe": 2.5}
  assert [p.name for p in path.parent.iterdir()] == ["result.json"]  # no temp left


def test_read_json_missing_and_corrupt(tmp_path):
  assert fsutil.read_json(tmp_path / "none.json") is None
  (tmp_path / "bad.json").write_text("{half")
  with pytest.raises(ValueError, match=r"bad\.json: not valid JSON"):
    fsutil.read_json(tmp_path / "bad.json")


def test_lock_excludes_another_process(tmp_path):
  path = tmp_path / "cell.lock"
  lock = fsutil.FileLock(path)
  assert lock.acquire()
  code = ("import sys; from vot_jax.fsutil import FileLock; "
          f"sys.exit(0 if FileLock({str(path)!r}).acquire() else 3)")
  assert subprocess.run([sys.executable, "-c", code]).returncode == 3
  lock.release()
  assert not path.exists()
  assert subprocess.run([sys.executable, "-c", code]).returncode == 0


def test_lock_of_a_dead_process_is_taken_over(tmp_path):
  path = tmp_path / "cell.lock"
  # A child takes the lock and is killed with SIGKILL: no chance to clean up.
  child = subprocess.Popen([sys.executable, "-c",
                            "import time; from vot_jax.fsutil import FileLock; "
                            f"assert FileLock({str(path)!r}).acquire(); time.sleep(60)"])
  deadline = time.time() + 60
  while not path.exists() and time.time() < deadline:
    time.sleep(0.05)
  time.sleep(0.2)
  assert not fsutil.FileLock(path).acquire()
  child.kill()
  child.wait()
  lock = fsutil.FileLock(path)
  assert lock.acquire()
  assert json.loads(path.read_text())["pid"] == os.getpid()
  lock.release()


def test_a_process_killed_while_taking_a_lock_never_blocks_the_next_owner(tmp_path):
  # kill -9 at random moments of a loop of acquire and release: whatever it left, a live
  # process takes the lock at once. Created empty and written afterwards, a lock was left
  # nameless by some of these kills and then blocked for stale_after (a sweep's cell, 2 min).
  path = tmp_path / "cell.lock"
  loop = ("from vot_jax.fsutil import FileLock\n"
          f"lock = FileLock({str(path)!r})\nprint(flush=True)\n"
          "while True:\n  if lock.acquire():\n    lock.release()\n")
  rng = random.Random(0)
  for _ in range(60):
    child = subprocess.Popen([sys.executable, "-c", loop], stdout=subprocess.PIPE)
    child.stdout.readline()
    time.sleep(rng.uniform(0.005, 0.03))
    child.kill()
    child.wait()
    child.stdout.close()
    lock = fsutil.FileLock(path)
    assert lock.acquire(), path.read_text()
    lock.release()


def test_other_hosts_lock_is_stale_only_without_heartbeat(tmp_path):
  path = tmp_path / "cell.lock"
  path.write_text(json.dumps({"host": "node-elsewhere", "pid": 1}))
  assert not fsutil.FileLock(path, stale_after=60).acquire()  # fresh: its owner may be alive
  old = time.time() - 120
  os.utime(path, (old, old))
  lock = fsutil.FileLock(path, stale_after=60)
  assert lock.acquire()
  lock.release()


def test_heartbeat_keeps_the_lock_fresh(tmp_path):
  path = tmp_path / "cell.lock"
  lock = fsutil.FileLock(path, heartbeat=0.05)
  assert lock.acquire()
  old = time.time() - 1000
  os.utime(path, (old, old))
  time.sleep(0.3)
  assert time.time() - path.stat().st_mtime < 10
  lock.release()


def test_held_without_wait_raises(tmp_path):
  path = tmp_path / "cell.lock"
  with (fsutil.FileLock(path).held(),
        pytest.raises(fsutil.LockHeld, match=r"cell\.lock"),
        fsutil.FileLock(path).held(wait=False)):
    pass

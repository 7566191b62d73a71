"""A pool of worker processes that never import the caller's __main__.

Used by the builder (decoding recordings) and the simulator (writing them). Workers
are fresh interpreters started with subprocess, not multiprocessing: spawn and
forkserver children re-import the parent's __main__ (as __mp_main__) before they
work, so a user's script without an `if __name__ == "__main__":` guard would start
its job again in every worker, fail, be replaced, and never finish; fork is unsafe
once TensorFlow or JAX have started threads.
"""

from __future__ import annotations

import contextlib
import multiprocessing.connection
import os
import pickle
import signal
import subprocess
import sys
import time
from collections.abc import Callable, Iterable, Iterator
from typing import Any

# A job of this package (decoding or simulating one recording) takes seconds; one running
# this long is stuck.
JOB_TIMEOUT_S = 300.0
# The worker: a fresh interpreter that takes the parent's sys.path (the first pickle on its
# stdin), then imports only this module (and what the jobs' functions need).
_WORKER_MAIN = ("import pickle, sys; sys.path[:] = pickle.load(sys.stdin.buffer); "
                "from tfds_cloudgripper.workers import serve; serve()")


class WorkerDied(RuntimeError):
  """A worker process ended (killed, out of memory, crashed) or stalled holding `job`."""

  def __init__(self, message: str, job: Any):
    super().__init__(message)
    self.job = job


def serve() -> None:
  """A worker's loop: (fn, job) pickles from stdin, fn(job) pickles to the original stdout."""
  import cv2  # every job here is OpenCV work

  signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C reaches the parent, which stops us
  cv2.setNumThreads(1)  # parallelism comes from the processes
  results = os.fdopen(os.dup(1), "wb")
  os.dup2(2, 1)  # a library's stray print goes to stderr, not into the results
  jobs = sys.stdin.buffer
  while True:
    try:
      fn, job = pickle.load(jobs)
    except EOFError:  # the parent closed the pool, or died
      return
    pickle.dump(fn(job), results, pickle.HIGHEST_PROTOCOL)
    results.flush()


def _cause(returncode: int) -> str:
  if returncode < 0:
    name = signal.Signals(-returncode).name
    oom = " (the kernel's out-of-memory killer sends this)" if name == "SIGKILL" else ""
    return f"was killed by {name}{oom}"
  return f"exited with status {returncode} (its error output is above)"


class WorkerPool:
  """Runs fn(job) in worker processes, yielding results in order, a bounded window ahead.

  A worker imports nothing of the caller's: `fn`, and the classes in a job, must be
  importable by name, so a plain script, a notebook, `python -c` and the CLIs all work.
  Each worker holds one job at a time, so a worker that dies or stalls names its job:
  `imap` raises WorkerDied within a second of the death. `what` names the workers in
  that error ("decode worker pid 123 was killed by SIGKILL").

  At most `2 * workers` results are pending, so memory does not grow with the
  number of jobs however slowly the consumer takes them. With workers == 1 it runs
  in this process.
  """

  def __init__(self, workers: int, job_timeout_s: float = JOB_TIMEOUT_S, what: str = "worker"):
    self.workers = max(1, workers)
    self.what = what
    self.job_timeout_s = job_timeout_s
    self._procs: list[subprocess.Popen] = []
    self._busy: dict[int, tuple[int, Any, float]] = {}  # worker -> (job index, job, start)
    if self.workers > 1:
      try:
        for _ in range(self.workers):
          proc = subprocess.Popen([sys.executable, "-c", _WORKER_MAIN],
                                  stdin=subprocess.PIPE, stdout=subprocess.PIPE)
          self._procs.append(proc)
          try:
            pickle.dump(sys.path, proc.stdin, pickle.HIGHEST_PROTOCOL)
            proc.stdin.flush()
          except BrokenPipeError:
            raise self._died(len(self._procs) - 1, None) from None
      except BaseException:
        self.close()
        raise

  @property
  def pids(self) -> list[int]:
    """The worker processes' ids, in the order jobs are handed out."""
    return [proc.pid for proc in self._procs]

  def _died(self, worker: int, job: Any, cause: str | None = None) -> WorkerDied:
    proc = self._procs[worker]
    if cause is None:
      try:
        cause = _cause(proc.wait(timeout=5))
      except subprocess.TimeoutExpired:
        cause = "closed its result pipe but did not exit"
    proc.kill()  # a no-op on a dead process
    self._busy.pop(worker, None)
    return WorkerDied(f"{self.what} pid {proc.pid} {cause}", job)

  def _send(self, worker: int, fn: Callable[[Any], Any], index: int, job: Any) -> None:
    self._busy[worker] = (index, job, time.monotonic())
    proc = self._procs[worker]
    try:
      pickle.dump((fn, job), proc.stdin, pickle.HIGHEST_PROTOCOL)
      proc.stdin.flush()
    except BrokenPipeError:  # it died while idle
      raise self._died(worker, job) from None

  def _receive(self, ready: list[Any], done: dict[int, Any]) -> None:
    """Collects finished jobs into `done`; raises WorkerDied for a dead or stalled worker."""
    now = time.monotonic()
    for worker, (index, job, start) in list(self._busy.items()):
      proc = self._procs[worker]
      if proc.stdout in ready:
        try:
          done[index] = pickle.load(proc.stdout)
        except (EOFError, pickle.UnpicklingError):  # died before or while writing
          raise self._died(worker, job) from None
        del self._busy[worker]
      elif proc.poll() is not None:
        raise self._died(worker, job)
      elif now - start > self.job_timeout_s:
        raise self._died(worker, job, f"was stopped: no result after {self.job_timeout_s:g} s")

  def imap(self, fn: Callable[[Any], Any], jobs: Iterable[Any]) -> Iterator[Any]:
    if not self._procs:
      yield from map(fn, jobs)
      return
    jobs = enumerate(jobs)
    done: dict[int, Any] = {}
    next_index, more = 0, True
    while True:
      for worker in range(len(self._procs)):
        if not more or len(self._busy) + len(done) >= 2 * self.workers:
          break
        if worker not in self._busy:
          item = next(jobs, None)
          if item is None:
            more = False
          else:
            self._send(worker, fn, *item)
      if next_index in done:
        yield done.pop(next_index)
        next_index += 1
      elif self._busy:
        # The timeout bounds how late a death without EOF (or a stall) is noticed.
        ready = multiprocessing.connection.wait(
            [self._procs[w].stdout for w in self._busy], timeout=1.0)
        self._receive(ready, done)
      else:
        return

  def close(self) -> None:
    """Stops the workers: at once for those still holding a job (the caller gave up)."""
    procs, self._procs = self._procs, []
    for worker, proc in enumerate(procs):
      if worker in self._busy:
        proc.kill()
      with contextlib.suppress(OSError):  # a dead worker's pipe
        proc.stdin.close()  # EOF: an idle worker returns
    self._busy.clear()
    deadline = time.monotonic() + 5.0
    for proc in procs:
      try:
        proc.wait(timeout=max(0.0, deadline - time.monotonic()))
      except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()
      proc.stdout.close()

  def __enter__(self) -> WorkerPool:
    return self

  def __exit__(self, *exc) -> None:
    self.close()

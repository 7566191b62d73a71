"""The worker pool: results in order, a dead or stalled worker named with its job."""

import ctypes
import math
import os
import time
from pathlib import Path

import pytest

from tfds_cloudgripper import workers


@pytest.mark.parametrize("fn,job,cause", [
    (os._exit, 3, "exited with status 3"),
    (ctypes.string_at, 0, "was killed by SIGSEGV"),  # reads address 0: a crash in C code
    (time.sleep, 60, "was stopped: no result after 2 s"),
])
def test_the_pool_names_the_job_of_a_worker_that_dies_or_stalls(fn, job, cause):
  start = time.monotonic()
  with workers.WorkerPool(2, job_timeout_s=2 if fn is time.sleep else 60, what="test worker") as pool:
    results = pool.imap(fn, [job])
    with pytest.raises(workers.WorkerDied, match=rf"test worker pid \d+ {cause}") as err:
      next(results)
  assert err.value.job == job
  assert time.monotonic() - start < 15  # worker start-up included


def test_the_pool_yields_in_order_whatever_finishes_first():
  with workers.WorkerPool(2) as pool:
    assert list(pool.imap(math.sqrt, [16.0, 1.0, 4.0, 9.0, 0.0])) == [4.0, 1.0, 2.0, 3.0, 0.0]
    assert list(pool.imap(math.sqrt, [])) == []
    pids = pool.pids
  assert len(pids) == 2 and not any(Path(f"/proc/{p}").exists() for p in pids)

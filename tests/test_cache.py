"""The resident training split (--cache device / host): the same batches as streaming, the
same trained parameters on 1 and 8 devices, exact resume after kill -9, and the refusal
when it does not fit.

End-to-end runs use the session's mini data and compilation cache (tests/conftest.py).
"""

from __future__ import annotations

import dataclasses
import os
import signal
import subprocess
import time

import jax
import numpy as np
import pytest
from conftest import MINI_SIZE, MINI_STRIDE

from vot_jax import cache, data, parallel, train, train_cli
from vot_jax.config import TrainConfig


def _fake_split(n: int) -> list[dict]:
  rng = np.random.default_rng(1)
  return [{"video": rng.integers(0, 256, (2, 4, 4, 3), dtype=np.uint8),
           "label": rng.random((12, 16)).astype(np.float32), "id": f"v{i}"} for i in range(n)]


def test_resident_batches_are_the_streamed_batches_from_any_position():
  source, n, batch, epochs = _fake_split(11), 10, 4, 3  # max_examples 10 of 11; 2 steps/epoch
  mesh = parallel.make_mesh(jax.devices()[:1])
  start = data.DataState(epoch=1, batch=1)
  streamed = list(data.train_batches(source, global_batch=batch, epochs=epochs, seed=7,
                                     start=start, max_examples=n))
  assert len(streamed) == 3
  device = list(cache.DeviceCache(source, n, mesh, progress=False).batches(
      global_batch=batch, epochs=epochs, seed=7, start=start))
  host = list(cache.HostCache(source, n, progress=False).batches(
      global_batch=batch, epochs=epochs, seed=7, start=start, mesh=mesh))
  for want, *got in zip(streamed, device, host, strict=True):
    for b in got:
      assert b["video"].dtype == np.uint8 and b["label"].dtype == np.float32
      for k in cache.FIELDS:
        np.testing.assert_array_equal(np.asarray(b[k]), want[k])
  # Another epoch is another order (the streamed one): not a constant replay.
  assert not np.array_equal(np.asarray(device[0]["video"]), np.asarray(device[1]["video"]))


def test_check_fits_names_both_numbers_and_the_ways_out():
  cache.check_fits(cache_bytes=60, step_bytes=40, free_bytes=100, where="device", devices=8)
  with pytest.raises(cache.CacheDoesNotFitError) as e:
    cache.check_fits(cache_bytes=61 * 2**20, step_bytes=40 * 2**20, free_bytes=100 * 2**20,
                     where="device", devices=8)
  msg = str(e.value)
  assert "needs 61 MiB per device (63,963,136 bytes) beside the 40 MiB" in msg
  assert "only 100 MiB (104,857,600 bytes) is free" in msg
  assert "--cache none (streaming)" in msg and "more devices (8 now)" in msg


def test_device_cache_trains_bit_equal_to_streaming_on_one_and_eight_devices(mini, tiny_run,
                                                                             tmp_path):
  _, streamed = tiny_run
  runs = [(tmp_path / mode, ("--cache", mode), None) for mode in ("device", "host")]
  runs += [(tmp_path / f"eight_{mode}", ("--cache", mode, "--batch-size", "8"), 8)
           for mode in ("none", "device")]
  device, host, eight_none, eight_device = mini.train_results(runs)
  assert device["params_sha256"] == host["params_sha256"] == streamed["params_sha256"]
  assert eight_device["devices"] == 8 and eight_device["steps"] == 4
  assert eight_device["params_sha256"] == eight_none["params_sha256"]


def test_device_cache_resumes_exactly_after_kill_9(mini, tiny_run, tmp_path):
  _, whole = tiny_run
  cut = tmp_path / "cut"
  proc = subprocess.Popen(mini.train_args(cut, "--cache", "device"), env=mini.env,
                          stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
  deadline = time.time() + 300
  while not (cut / "checkpoints" / "2").is_dir() and proc.poll() is None:
    assert time.time() < deadline
    time.sleep(0.05)
  os.kill(proc.pid, signal.SIGKILL)
  proc.wait()
  assert not (cut / "result.json").exists()
  resumed = mini.train_result(cut, "--cache", "device")
  assert resumed["params_sha256"] == whole["params_sha256"]


def test_a_split_that_does_not_fit_stops_before_decoding(mini, tmp_path, monkeypatch):
  w = tmp_path / "small"
  args = train_cli.build_parser().parse_args(mini.train_args(w, "--cache", "device")[3:])
  config = dataclasses.replace(TrainConfig(**vars(args)), workdir=str(w))
  monkeypatch.setattr(cache, "free_device_bytes", lambda mesh: 2**20)  # 1 MiB free
  decoded = []
  monkeypatch.setattr(cache, "decode_rows", lambda *a, **k: decoded.append(1))
  with pytest.raises(cache.CacheDoesNotFitError) as e:
    train.train(config)
  # 16 videos of 7 x 32 x 32 x 3 bytes and 12 x 16 float32 labels, on one device.
  frames = len(range(0, 50, MINI_STRIDE))
  needed = 16 * (frames * MINI_SIZE**2 * 3 + 12 * 16 * 4)
  assert f"needs {needed / 2**20:.2g} MiB per device ({needed:,} bytes)" in str(e.value)
  assert "only 1 MiB (1,048,576 bytes) is free" in str(e.value)
  assert "--cache none (streaming)" in str(e.value)
  assert not decoded and not list((w / "checkpoints").glob("[0-9]*"))

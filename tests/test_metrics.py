"""Metric files: metrics.jsonl lines, resume truncation, and TensorBoard events read back
by TensorBoard's own reader."""

import json

import pytest

from vot_jax import metrics


def test_events_and_lines_read_back(tmp_path):
  w = metrics.MetricWriter(tmp_path / "metrics.jsonl", tmp_path / "tb", resume_step=0)
  w.write(3, {"loss": 1.5, "learning_rate": 1e-4, "wall_time": 1e9})
  w.write(7, {"loss": 0.25})
  w.write(7, {"test/pe": 99.0}, jsonl=False)
  w.close()
  lines = [json.loads(x) for x in (tmp_path / "metrics.jsonl").read_text().splitlines()]
  assert lines == [{"step": 3, "loss": 1.5, "learning_rate": 1e-4, "wall_time": 1e9},
                   {"step": 7, "loss": 0.25}]
  event_accumulator = pytest.importorskip("tensorboard.backend.event_processing.event_accumulator")
  acc = event_accumulator.EventAccumulator(str(tmp_path / "tb"))
  acc.Reload()
  assert sorted(acc.Tags()["scalars"]) == ["learning_rate", "loss", "test/pe"]  # no wall_time
  assert [(e.step, e.value) for e in acc.Scalars("loss")] == [(3, 1.5), (7, 0.25)]
  assert acc.Scalars("learning_rate")[0].value == pytest.approx(1e-4)


def test_resume_drops_lines_past_the_checkpoint_and_a_torn_tail(tmp_path):
  path = tmp_path / "metrics.jsonl"
  path.write_text("".join(json.dumps({"step": s}) + "\n" for s in (1, 2, 3, 4)) + '{"st')
  metrics.truncate(path, 2)
  assert path.read_text().splitlines() == ['{"step": 1}', '{"step": 2}']
  path.write_text('{"step": 1}\n{"st\n{"step": 2}\n')
  metrics.truncate(path, 5)
  assert path.read_text().splitlines() == ['{"step": 1}']
  disabled = metrics.MetricWriter(path, tmp_path / "tb", resume_step=0, enabled=False)
  disabled.write(9, {"loss": 1.0})
  disabled.close()
  assert path.read_text().splitlines() == ['{"step": 1}'] and not (tmp_path / "tb").exists()

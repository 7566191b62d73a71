"""bench/gpu.sh keeps working where no GPU is lent: its --dry-run runs every stage on CPU."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.slow  # about 100 s on 2 busy cores: five stages, three compiles of the tiny step
def test_gpu_sh_dry_run_runs_every_stage_and_prints_the_summary(cpu_env, tmp_path):
  env = dict(cpu_env, PYTHON=sys.executable, PYTHONPATH=str(ROOT))
  env.pop("OUT", None)
  proc = subprocess.run(["bash", str(ROOT / "bench" / "gpu.sh"), "--dry-run", str(tmp_path)],
                        env=env, capture_output=True, text=True, timeout=900, cwd=ROOT)
  assert proc.returncode == 0, proc.stderr[-3000:]
  summary = (tmp_path / "summary.txt").read_text()
  assert summary == proc.stdout
  for stage in ("data", "model_step", "train_throughput", "memory", "train_run"):
    assert f"| {stage} | ok |" in summary, summary
  assert "end to end, --cache device" in summary and "swin        float32   on " in summary
  assert "8 steps: mean loss of the first" in summary
  assert os.path.exists(tmp_path / "run" / "result.json")

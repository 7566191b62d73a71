"""What every benchmark prints about the machine it ran on."""

from __future__ import annotations

import os
import platform
import subprocess


def malloc_description() -> str:
  """glibc's malloc settings from the environment: on the CPU they change a training step's
  time and peak memory (bench/RESULTS.md, "Host memory, continued")."""
  tunables = os.environ.get("GLIBC_TUNABLES")
  return f"GLIBC_TUNABLES={tunables}" if tunables else "glibc malloc defaults"


def cpu_description() -> str:
  """CPU model, core count, load average (the machine is shared: say how busy) and the
  malloc settings."""
  model = platform.processor() or "unknown CPU"
  try:
    out = subprocess.run(["lscpu"], capture_output=True, text=True, check=True).stdout
    model = next(line.split(":", 1)[1].strip() for line in out.splitlines()
                 if line.startswith("Model name"))
  except (OSError, subprocess.CalledProcessError, StopIteration):
    pass
  load = ", ".join(f"{x:.1f}" for x in os.getloadavg())
  return f"{model}, {os.cpu_count()} cores, load average {load}; {malloc_description()}"

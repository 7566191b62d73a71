"""Mesh, shardings and multi-process start-up."""

from __future__ import annotations

import json
import os
import socket
import sys
import textwrap

import jax
import numpy as np
from conftest import run_side_by_side, xla_flags

from vot_jax import parallel


def test_multi_process_env_detects_launchers():
  assert parallel.multi_process_env({}) is None
  # One SLURM task (sbatch without srun, or srun -n1) is a single process.
  assert parallel.multi_process_env({"SLURM_STEP_NODELIST": "n1", "SLURM_NTASKS": "1"}) is None
  assert parallel.multi_process_env({"SLURM_STEP_NODELIST": "n[1-2]", "SLURM_NTASKS": "2"}) == "slurm"
  assert parallel.multi_process_env(
      {"OMPI_MCA_orte_hnp_uri": "x", "OMPI_COMM_WORLD_SIZE": "4"}) == "ompi"
  assert parallel.multi_process_env({"JAX_COORDINATOR_ADDRESS": "h:1"}) == "explicit"


def test_single_process_does_not_initialize():
  assert parallel.initialize_distributed() is False


def test_mesh_and_batch_round_trip():
  mesh = parallel.make_mesh()
  assert mesh.axis_names == ("data",)
  assert mesh.devices.size == jax.device_count()
  n = jax.device_count()
  batch = {"x": np.arange(2 * n * 3, dtype=np.float32).reshape(2 * n, 3)}
  g = parallel.to_global(batch, mesh)
  assert g["x"].sharding == parallel.batch_sharding(mesh)
  np.testing.assert_array_equal(parallel.to_host(g["x"]), batch["x"])


_SCRIPT = textwrap.dedent("""
    import json, sys
    from vot_jax import parallel
    parallel.initialize_distributed()
    import jax, numpy as np
    mesh = parallel.make_mesh()
    p = jax.process_index()
    local = np.arange(4, dtype=np.float32)[:, None] + 10 * p  # this process's 4 rows
    g = parallel.to_global({"x": local}, mesh)["x"]
    total = jax.jit(lambda x: x.sum(), out_shardings=parallel.replicated(mesh))(g)
    print(json.dumps({"p": p, "devices": jax.device_count(), "shape": list(g.shape),
                      "rows": parallel.to_host(g)[:, 0].tolist(),
                      "sum": float(parallel.to_host(total)),
                      "local": parallel.local_batch_size(8, mesh)}))
    try:
      parallel.local_batch_size(6, mesh)
    except ValueError as e:
      print(json.dumps({"uneven": str(e)}))
""")


def _free_port() -> int:
  with socket.socket() as s:
    s.bind(("localhost", 0))
    return s.getsockname()[1]


def test_two_processes_assemble_one_global_batch():
  """Two processes with two CPU devices each: a batch made of both processes' rows."""
  port = _free_port()
  commands = [([sys.executable, "-c", _SCRIPT],
               dict(os.environ, JAX_COORDINATOR_ADDRESS=f"localhost:{port}",
                    JAX_NUM_PROCESSES="2", JAX_PROCESS_ID=str(pid),
                    XLA_FLAGS=xla_flags(2), JAX_PLATFORMS="cpu"))
              for pid in range(2)]
  outs = run_side_by_side(commands, timeout=180)
  for p in outs:
    assert p.returncode == 0, p.stderr[-2000:]
  for p in outs:
    r, uneven = (json.loads(line) for line in p.stdout.strip().splitlines()[-2:])
    assert "does not split over 4 devices" in uneven["uneven"]
    assert r["devices"] == 4 and r["shape"] == [8, 1] and r["local"] == 4
    assert r["rows"] == [0, 1, 2, 3, 10, 11, 12, 13]
    assert r["sum"] == sum(r["rows"])

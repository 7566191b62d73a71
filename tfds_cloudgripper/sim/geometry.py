"""Shared 3D shapes (mm): the physics uses their footprints, the cameras draw their faces."""

from __future__ import annotations

import functools

import numpy as np


@functools.cache
def icosahedron(edge: float) -> tuple[np.ndarray, np.ndarray]:
  """Regular icosahedron resting on a face: vertices (12, 3) with z in [0, h], faces (20, 3).

  The body is centrally symmetric, so its centre (and the centroid of its
  footprint) projects to xy = (0, 0). Faces are wound counter-clockwise seen
  from outside.
  """
  phi = (1 + 5**0.5) / 2
  v = []
  for a in (-1, 1):
    for b in (-phi, phi):
      v += [(0, a, b), (a, b, 0), (b, 0, a)]
  verts = np.array(v, np.float64)
  # Faces are the vertex triples that are mutually one edge (length 2) apart.
  dist = np.linalg.norm(verts[:, None] - verts[None], axis=-1)
  near = np.isclose(dist, 2.0)
  faces = []
  for i in range(12):
    for j in range(i + 1, 12):
      for k in range(j + 1, 12):
        if near[i, j] and near[j, k] and near[i, k]:
          tri = [i, j, k]
          normal = np.cross(verts[j] - verts[i], verts[k] - verts[i])
          if normal @ verts[tri].mean(0) < 0:
            tri = [i, k, j]
          faces.append(tri)
  faces = np.array(faces)
  # Rotate face 0's outward normal onto -z, so the body rests on it.
  n = _unit(np.cross(verts[faces[0, 1]] - verts[faces[0, 0]], verts[faces[0, 2]] - verts[faces[0, 0]]))
  verts = verts @ _rotation_onto(n, np.array([0.0, 0.0, -1.0])).T
  verts *= edge / 2.0
  verts[:, 2] -= verts[:, 2].min()
  return verts, faces


def box(size_x: float, size_y: float, z0: float, z1: float) -> tuple[np.ndarray, np.ndarray]:
  """Axis-aligned box centred on xy = 0: vertices (8, 3), quad faces (6, 4) wound outward."""
  hx, hy = size_x / 2, size_y / 2
  verts = np.array([(x, y, z) for z in (z0, z1) for y in (-hy, hy) for x in (-hx, hx)], np.float64)
  faces = np.array([
      (0, 2, 3, 1),  # bottom
      (4, 5, 7, 6),  # top
      (0, 1, 5, 4),  # -y
      (2, 6, 7, 3),  # +y
      (0, 4, 6, 2),  # -x
      (1, 3, 7, 5),  # +x
  ])
  return verts, faces


def footprint(verts: np.ndarray) -> np.ndarray:
  """Convex hull of the vertices' xy projection, counter-clockwise (n, 2)."""
  pts = sorted({(round(x, 9), round(y, 9)) for x, y in verts[:, :2]})

  def cross(o, a, b):
    return (a[0] - o[0]) * (b[1] - o[1]) - (a[1] - o[1]) * (b[0] - o[0])

  lower, upper = [], []
  for p in pts:
    while len(lower) >= 2 and cross(lower[-2], lower[-1], p) <= 1e-9:
      lower.pop()
    lower.append(p)
  for p in reversed(pts):
    while len(upper) >= 2 and cross(upper[-2], upper[-1], p) <= 1e-9:
      upper.pop()
    upper.append(p)
  return np.array(lower[:-1] + upper[:-1], np.float64)


def rotate_z(verts: np.ndarray, angle: float, x: float, y: float) -> np.ndarray:
  """Rotates (n, 3) vertices by `angle` about z and moves them to (x, y)."""
  c, s = np.cos(angle), np.sin(angle)
  out = verts @ np.array([[c, s, 0], [-s, c, 0], [0, 0, 1]])
  out[:, 0] += x
  out[:, 1] += y
  return out


def _unit(v: np.ndarray) -> np.ndarray:
  return v / np.linalg.norm(v)


def _rotation_onto(a: np.ndarray, b: np.ndarray) -> np.ndarray:
  """Rotation matrix taking unit vector a onto unit vector b (Rodrigues)."""
  v = np.cross(a, b)
  c = float(a @ b)
  if np.isclose(c, -1.0):
    axis = _unit(np.cross(a, [1.0, 0.0, 0.0] if abs(a[0]) < 0.9 else [0.0, 1.0, 0.0]))
    return 2 * np.outer(axis, axis) - np.eye(3)
  vx = np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])
  return np.eye(3) + vx + vx @ vx / (1 + c)

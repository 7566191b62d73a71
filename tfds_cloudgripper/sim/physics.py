"""Planar pushing in pymunk: a 15 x 15 cm walled plate, a target, background objects, a gripper.

Units are mm, kg and s. Friction against the plate is top-down: each body is
tied to the static body by a pivot joint and a gear joint with no bias and a
capped force (Coulomb friction mu * m * g) and torque, the standard pymunk way
to get friction in a gravity-free top-down world. A rolling ball has a tiny
coefficient (rolling resistance) so it travels far and bounces off the walls;
foam and sliding plastic stop soon after the gripper lets go.

The gripper is a kinematic body: it travels lifted (colliding with nothing),
lowers onto a free spot, pushes in a straight line, lifts again. Most pushes
are aimed through an object, mostly the target, from a start point behind it
(or, by a wall, beside it), so that the trajectories are rich; the others go
anywhere in the gripper's range.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import types
from collections.abc import Iterator, Mapping

import numpy as np
import pymunk

from tfds_cloudgripper.sim import geometry
from tfds_cloudgripper.subsets import BACKGROUND_COLOR, Subset

WORKSPACE_MM = 150.0
WALL_HEIGHT_MM = 25.0
WALL_THICKNESS_MM = 8.0
FPS = 5
FRAMES = 50
SUBSTEPS = 24  # physics steps per video frame: 120 Hz
GRAVITY = 9810.0  # mm / s^2

# Gripper: two fingers side by side form a 44 x 12 mm pusher at the plate.
GRIPPER_LENGTH_MM = 44.0
GRIPPER_DEPTH_MM = 12.0
GRIPPER_LIFT_MM = 45.0  # travel height of the finger tips
GRIPPER_TRAVEL_SPEED = 260.0  # mm/s, lifted
GRIPPER_LOWER_SPEED = 180.0  # mm/s, vertical
# Calibrated on the real occlusion rates of the four ball subsets (docs/simulator.md):
# a push is aimed at an object with the probability keyed by the number of background
# objects (was 0.8 for all), and, with background objects on the plate, at the target
# with the probability keyed by their number (else at one of them; was always the
# target). More pushes near the target hide it more often: the real Double recordings
# are the most occluded, Triple and Quadruple less than Single.
AIMED_PUSH_PROBABILITY: Mapping[int, float] = types.MappingProxyType(
    {0: 0.65, 1: 0.95, 2: 0.65, 4: 0.65})
TARGET_AIM_PROBABILITY: Mapping[int, float] = types.MappingProxyType({2: 0.8, 4: 0.25})
# With two background objects the real rates spread wider than per-push chance gives (p10
# 0.06, p90 0.55): each recording draws its own target share, Beta-distributed about the
# one above with this concentration, so some recordings push mostly the target and some
# mostly the others. Counts not listed keep one share for every recording.
TARGET_AIM_CONCENTRATION: Mapping[int, float] = types.MappingProxyType({2: 2.0})
MAX_PENETRATION_MM = 0.8  # a deeper contact during a push means it jams: stop
# The rolling ball's radius (was 17): the top camera then records an unoccluded ball at
# about the authors' Ball threshold, 7000 px at 1280x720, which their formula takes as
# its whole area. Their Foam threshold, 10000 px, says the foam ball looks larger.
BALL_RADIUS_MM = 12.5
FOAM_RADIUS_MM = 17.0


@dataclasses.dataclass(frozen=True)
class Material:
  """How a body meets the plate and the other bodies."""

  plate_friction: float  # Coulomb coefficient against the plate (rolling resistance for balls)
  elasticity: float
  surface_friction: float  # against other bodies, the walls and the gripper


ROLLING = Material(plate_friction=0.008, elasticity=0.85, surface_friction=0.4)
FOAM = Material(plate_friction=0.9, elasticity=0.1, surface_friction=1.0)
PLASTIC = Material(plate_friction=0.3, elasticity=0.3, surface_friction=0.35)
STATIC_CUBE = Material(plate_friction=6.0, elasticity=0.2, surface_friction=0.6)
WALL = Material(plate_friction=0.0, elasticity=0.8, surface_friction=0.3)


@dataclasses.dataclass(frozen=True)
class ObjectSpec:
  """One body on the plate. `size` is a radius (sphere), side (cube) or edge (icosahedron)."""

  shape: str  # "sphere", "cube" or "icosahedron"
  size: float
  mass: float  # kg
  color: str
  material: Material

  @property
  def radius(self) -> float:
    """Circumradius of the footprint (mm)."""
    return _radius(self.shape, self.size)

  @property
  def height(self) -> float:
    return 2 * self.size if self.shape == "sphere" else float(self.mesh()[0][:, 2].max())

  def mesh(self) -> tuple[np.ndarray, np.ndarray]:
    """Vertices and faces of a polyhedral body, standing on the plate."""
    return _mesh(self.shape, self.size)

  def outline(self) -> np.ndarray:
    """Footprint polygon (n, 2) of a polyhedral body, about its centre."""
    return _outline(self.shape, self.size)


@functools.cache
def _mesh(shape: str, size: float) -> tuple[np.ndarray, np.ndarray]:
  if shape == "cube":
    return geometry.box(size, size, 0.0, size)
  if shape == "icosahedron":
    return geometry.icosahedron(size)
  raise ValueError(f"a {shape} has no mesh")


@functools.cache
def _outline(shape: str, size: float) -> np.ndarray:
  return geometry.footprint(_mesh(shape, size)[0])


@functools.cache
def _radius(shape: str, size: float) -> float:
  return size if shape == "sphere" else float(np.linalg.norm(_outline(shape, size), axis=1).max())


def target_spec(subset: Subset) -> ObjectSpec:
  """The target object of a subset: shape and colour from the table, material from friction."""
  if subset.shape == "sphere":
    if subset.friction == "low":
      return ObjectSpec("sphere", BALL_RADIUS_MM, 0.03, subset.color, ROLLING)
    return ObjectSpec("sphere", FOAM_RADIUS_MM, 0.012, subset.color, FOAM)
  if subset.shape == "cube":
    return ObjectSpec("cube", 30.0, 0.03, subset.color, PLASTIC)
  if subset.shape == "icosahedron":
    return ObjectSpec("icosahedron", 20.0, 0.03, subset.color, PLASTIC)
  raise ValueError(f"subset {subset.name}: unknown shape {subset.shape!r}")


def background_specs(subset: Subset) -> tuple[ObjectSpec, ...]:
  """Background objects: rolling balls, or cubes that barely move (Quintuple_Static)."""
  if subset.background_kind == "none":
    return ()
  if subset.background_kind == "ball":
    spec = ObjectSpec("sphere", 15.0, 0.025, BACKGROUND_COLOR, ROLLING)
  elif subset.background_kind == "cube":
    spec = ObjectSpec("cube", 26.0, 0.2, BACKGROUND_COLOR, STATIC_CUBE)
  else:
    raise ValueError(f"subset {subset.name}: unknown background kind {subset.background_kind!r}")
  return (spec,) * subset.background_count


@dataclasses.dataclass(frozen=True)
class Trajectory:
  """Physics state at each video frame. Object 0 is the target."""

  objects: tuple[ObjectSpec, ...]
  xy: np.ndarray  # (T, K, 2) mm, plate frame (x right, y away from the top camera)
  angle: np.ndarray  # (T, K) rad
  gripper: np.ndarray  # (T, 4): x, y, angle (rad), lift of the finger tips (mm)

  @property
  def gripper_down(self) -> np.ndarray:
    """(T,) bool: the fingers touch the plate."""
    return self.gripper[:, 3] <= 1e-6


@dataclasses.dataclass
class _World:
  """The live pymunk objects of one run (private, mutated only by `simulate`)."""

  space: pymunk.Space
  bodies: list[pymunk.Body]
  specs: tuple[ObjectSpec, ...]
  gripper: pymunk.Body
  gripper_shape: pymunk.Poly
  lift: float = GRIPPER_LIFT_MM


def simulate(subset: Subset, rng: np.random.Generator) -> Trajectory:
  """Runs one 10 s recording (50 frames at 5 fps) of `subset`."""
  specs = (target_spec(subset), *background_specs(subset))
  world = _make_world(specs, rng)
  dt = 1.0 / (FPS * SUBSTEPS)
  drive = _drive_gripper(world, rng, dt)
  xy = np.zeros((FRAMES, len(specs), 2))
  angle = np.zeros((FRAMES, len(specs)))
  gripper = np.zeros((FRAMES, 4))
  for t in range(FRAMES):
    if t:
      for _ in range(SUBSTEPS):
        next(drive)
        world.space.step(dt)
        _keep_inside(world)
    for k, body in enumerate(world.bodies):
      xy[t, k] = body.position
      angle[t, k] = body.angle
    g = world.gripper
    gripper[t] = (g.position.x, g.position.y, g.angle, world.lift)
  return Trajectory(specs, xy, angle, gripper)


def _make_world(specs: tuple[ObjectSpec, ...], rng: np.random.Generator) -> _World:
  space = pymunk.Space()
  space.iterations = 20
  _add_walls(space)
  bodies = []
  placed: list[tuple[np.ndarray, float]] = []
  for spec in specs:
    pos = _free_spot(rng, spec.radius, placed)
    placed.append((pos, spec.radius))
    bodies.append(_add_object(space, spec, pos, float(rng.uniform(0, 2 * math.pi))))
  gripper = pymunk.Body(body_type=pymunk.Body.KINEMATIC)
  gripper.position = tuple(rng.uniform(30.0, WORKSPACE_MM - 30.0, 2))
  gripper.angle = float(rng.uniform(0, math.pi))
  shape = pymunk.Poly.create_box(gripper, (GRIPPER_LENGTH_MM, GRIPPER_DEPTH_MM))
  shape.elasticity, shape.friction = 0.3, 0.6
  shape.filter = _NO_COLLISION
  space.add(gripper, shape)
  return _World(space, bodies, specs, gripper, shape)


_NO_COLLISION = pymunk.ShapeFilter(categories=0)
_COLLIDE = pymunk.ShapeFilter()


def _add_walls(space: pymunk.Space) -> None:
  w, t = WORKSPACE_MM, 40.0  # thick walls: nothing tunnels through them
  for x0, y0, x1, y1 in ((-t, -t, w + t, 0), (-t, w, w + t, w + t), (-t, 0, 0, w), (w, 0, w + t, w)):
    wall = pymunk.Poly(space.static_body, [(x0, y0), (x1, y0), (x1, y1), (x0, y1)])
    wall.elasticity, wall.friction = WALL.elasticity, WALL.surface_friction
    space.add(wall)


def _add_object(space: pymunk.Space, spec: ObjectSpec, pos, angle: float) -> pymunk.Body:
  if spec.shape == "sphere":
    moment = pymunk.moment_for_circle(spec.mass, 0, spec.size)
    body = pymunk.Body(spec.mass, moment)
    shape = pymunk.Circle(body, spec.size)
  else:
    outline = [tuple(p) for p in spec.outline()]
    body = pymunk.Body(spec.mass, pymunk.moment_for_poly(spec.mass, outline))
    shape = pymunk.Poly(body, outline)
  body.position = tuple(pos)
  body.angle = angle
  shape.elasticity = spec.material.elasticity
  shape.friction = spec.material.surface_friction
  normal_force = spec.mass * GRAVITY
  slide = pymunk.PivotJoint(space.static_body, body, (0, 0), (0, 0))
  slide.max_bias = 0
  slide.max_force = spec.material.plate_friction * normal_force
  # Spin friction of a flat contact patch ~ mu N times two thirds of its radius.
  spin = pymunk.GearJoint(space.static_body, body, 0.0, 1.0)
  spin.max_bias = 0
  spin.max_force = spec.material.plate_friction * normal_force * spec.radius * 2 / 3
  space.add(body, shape, slide, spin)
  return body


def _free_spot(rng: np.random.Generator, radius: float, placed) -> np.ndarray:
  margin = radius + 3.0
  for _ in range(1000):
    pos = rng.uniform(margin, WORKSPACE_MM - margin, 2)
    if all(np.linalg.norm(pos - p) > radius + r + 4.0 for p, r in placed):
      return pos
  raise RuntimeError("could not place the objects without overlap")


def _keep_inside(world: _World) -> None:
  """Puts back any body a hard squeeze pushed through a wall (rare, but never leave the plate)."""
  for body, spec in zip(world.bodies, world.specs, strict=True):
    lo, hi = spec.radius * 0.7, WORKSPACE_MM - spec.radius * 0.7
    x, y = body.position
    if not (lo <= x <= hi and lo <= y <= hi):
      body.position = (min(max(x, lo), hi), min(max(y, lo), hi))
      body.velocity = (0.0, 0.0)


@dataclasses.dataclass(frozen=True)
class _Push:
  start: np.ndarray
  angle: float  # gripper orientation: its long side faces the push direction
  direction: np.ndarray
  length: float
  speed: float


def _target_share(others: int, rng: np.random.Generator) -> float:
  """The share of aimed pushes that go to the target in one recording."""
  share = TARGET_AIM_PROBABILITY.get(others, 1.0)
  if others not in TARGET_AIM_CONCENTRATION:
    return share
  kappa = TARGET_AIM_CONCENTRATION[others]
  return float(rng.beta(share * kappa, (1.0 - share) * kappa))


def _plan_push(world: _World, rng: np.random.Generator, target_share: float) -> _Push | None:
  """A push through an object (the target with `target_share`), else anywhere it can reach."""
  centre = np.full(2, WORKSPACE_MM / 2)
  others = len(world.bodies) - 1
  aimed_probability = AIMED_PUSH_PROBABILITY.get(others, AIMED_PUSH_PROBABILITY[0])
  for _ in range(50):
    aimed = rng.random() < aimed_probability
    if aimed:
      k = 0
      if others and rng.random() >= target_share:
        k = 1 + int(rng.integers(others))  # a background object
      aim = np.array(world.bodies[k].position)
      aim_r = world.specs[k].radius
      # Mostly towards the middle, so an object by a wall is pushed along it or out.
      to_centre = centre - aim
      theta = math.atan2(to_centre[1], to_centre[0]) + rng.uniform(-1.9, 1.9)
      d = np.array([math.cos(theta), math.sin(theta)])
      side = np.array([-d[1], d[0]]) * rng.normal(0.0, 0.35 * aim_r)
      back = aim_r + GRIPPER_DEPTH_MM / 2 + rng.uniform(4.0, 35.0)
      start = aim - d * back + side
      length = back + rng.uniform(15.0, 80.0)
    else:
      theta = float(rng.uniform(0, 2 * math.pi))
      d = np.array([math.cos(theta), math.sin(theta)])
      start = rng.uniform(0.0, WORKSPACE_MM, 2)
      length = rng.uniform(30.0, 100.0)
    angle = theta + math.pi / 2  # the pusher's long side faces the push
    extent = _gripper_extent(angle)
    lo, hi = extent + 1.0, WORKSPACE_MM - extent - 1.0
    if aimed:  # an object by a wall: lower as near as the walls allow and push along it
      start = np.clip(start, lo, hi)
    if not (np.all(start >= lo) and np.all(start <= hi)) or not _clear(world, start, angle):
      continue
    length = min(length, _room(start, d, lo, hi))
    if length > 10.0:
      return _Push(start, angle, d, length, float(rng.uniform(70.0, 160.0)))
  return None  # no free spot this time (a crowded plate): wait lifted and try again


def _gripper_extent(angle: float) -> np.ndarray:
  """Half extents (x, y) of the pusher's footprint at `angle`."""
  c, s = abs(math.cos(angle)), abs(math.sin(angle))
  half_l, half_d = GRIPPER_LENGTH_MM / 2, GRIPPER_DEPTH_MM / 2
  return np.array([c * half_l + s * half_d, s * half_l + c * half_d])


def _clear(world: _World, point: np.ndarray, angle: float) -> bool:
  """The pusher lowered at `point` with orientation `angle` overlaps no body."""
  c, s = math.cos(angle), math.sin(angle)
  for body, spec in zip(world.bodies, world.specs, strict=True):
    dx, dy = np.array(body.position) - point
    along, across = abs(c * dx + s * dy), abs(-s * dx + c * dy)  # in the pusher's frame
    gap = math.hypot(max(along - GRIPPER_LENGTH_MM / 2, 0.0), max(across - GRIPPER_DEPTH_MM / 2, 0.0))
    if gap < spec.radius + 1.0:
      return False
  return True


def _room(start: np.ndarray, d: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> float:
  """How far the gripper can go from `start` along `d` staying within the box [lo, hi]."""
  t = np.inf
  for p, v, a, b in zip(start, d, lo, hi, strict=True):
    if v > 1e-9:
      t = min(t, (b - p) / v)
    elif v < -1e-9:
      t = min(t, (a - p) / v)
  return float(max(t, 0.0))


def _drive_gripper(world: _World, rng: np.random.Generator, dt: float) -> Iterator[None]:
  """Sets the gripper's state before each physics step, forever: travel, lower, push, lift."""
  g = world.gripper
  target_share = _target_share(len(world.bodies) - 1, rng)
  while True:
    push = _plan_push(world, rng, target_share)
    if push is None:
      for _ in range(SUBSTEPS):
        yield
      continue
    # Travel lifted to the start point, turning to the push orientation on the way.
    a0 = g.angle
    turn = (push.angle - a0 + math.pi / 2) % math.pi - math.pi / 2  # the pusher is symmetric
    p0 = np.array(g.position)
    steps = max(1, math.ceil(np.linalg.norm(push.start - p0) / (GRIPPER_TRAVEL_SPEED * dt)))
    for i in range(1, steps + 1):
      g.position = tuple(p0 + (push.start - p0) * i / steps)
      g.angle = a0 + turn * i / steps
      yield
    while world.lift > 0.0:
      world.lift = max(0.0, world.lift - GRIPPER_LOWER_SPEED * dt)
      yield
    world.gripper_shape.filter = _COLLIDE
    travelled = 0.0
    while travelled < push.length and not _squeezing(world, push.direction):
      g.velocity = tuple(push.direction * push.speed)
      travelled += push.speed * dt
      yield
    g.velocity = (0.0, 0.0)
    for _ in range(int(rng.integers(0, 4))):  # settle a moment before lifting
      yield
    world.gripper_shape.filter = _NO_COLLISION
    while world.lift < GRIPPER_LIFT_MM:
      world.lift = min(GRIPPER_LIFT_MM, world.lift + GRIPPER_LOWER_SPEED * dt)
      yield
    for _ in range(int(rng.integers(0, 15))):  # pause, lifted
      yield


def _squeezing(world: _World, direction: np.ndarray) -> bool:
  """True when the push jams: a body pressed into a wall or corner, or bodies pressed together.

  The real robot stalls there; here a kinematic pusher would drive the bodies
  into each other. Pushing a body obliquely along a wall is fine: it slides.
  """
  w = WORKSPACE_MM
  for body, spec in zip(world.bodies, world.specs, strict=True):
    if _deepest_contact(body, world.gripper_shape) < -MAX_PENETRATION_MM:
      return True
    x, y = body.position
    if world.gripper_shape.point_query((x, y)).distance - spec.radius > 1.5:
      continue
    into = 0.0
    for gap, normal in ((x, (-1, 0)), (w - x, (1, 0)), (y, (0, -1)), (w - y, (0, 1))):
      if gap - spec.radius < 1.5:
        into += max(0.0, float(direction @ normal))
    if into > 0.8:
      return True
  return False


def _deepest_contact(body: pymunk.Body, pusher: pymunk.Shape) -> float:
  """The most negative contact distance (penetration) of `body` with anything but the pusher."""
  deepest = [0.0]

  def visit(arbiter: pymunk.Arbiter) -> None:
    if pusher in arbiter.shapes:
      return
    for point in arbiter.contact_point_set.points:
      deepest[0] = min(deepest[0], point.distance)

  body.each_arbiter(visit)
  return deepest[0]

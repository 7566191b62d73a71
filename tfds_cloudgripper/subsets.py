"""The 18 CloudGripper-Push-1K sub-datasets: one table, used everywhere.

The simulator writes these folders, the builder's default mapping finds them,
and the sweep and reports name cells by `Subset.name`. Attributes follow the
paper (Sec. III, Table III): red ball and foam share shape and colour and
differ in friction; cube and icosahedron share material and differ in shape;
the green ball differs from the red ball in colour only; Quintuple_Static puts
four cubes where Quintuple has four balls.
"""

from __future__ import annotations

import argparse
import dataclasses

OBJECTS = ("ball", "cube", "foam", "icosahedron")
BACKGROUNDS = ("single", "double", "triple", "quintuple", "quintuple_static")


@dataclasses.dataclass(frozen=True)
class Subset:
  """One sub-dataset: the target object and what shares the workspace with it."""

  name: str  # builder config name, e.g. "ball_single"
  object: str  # one of OBJECTS
  color: str  # target colour name, as the colour tracker knows it
  shape: str  # "sphere", "cube" or "icosahedron"
  friction: str  # "low" (rolls far) or "high" (stops quickly)
  background: str  # one of BACKGROUNDS
  background_count: int  # objects besides the target: 0, 1, 2 or 4
  background_kind: str  # "none", "ball" (rolls) or "cube" (slides)
  object_folder: str  # release folder names, as the simulator writes them
  background_folder: str
  paper_train: int  # videos in the real release (paper, Table III)
  paper_test: int


_BACKGROUND_FOLDERS = {
    "single": ("Single", 0),
    "double": ("Double", 1),
    "triple": ("Triple", 2),
    "quintuple": ("Quadruple", 4),
    "quintuple_static": ("Quadruple_static", 4),
}

_TARGETS = {
    # object: (colour, shape, friction, release folder)
    "ball": ("red", "sphere", "low", "Ball"),
    "cube": ("blue", "cube", "high", "Cube"),
    "foam": ("red", "sphere", "high", "Foam"),
    "icosahedron": ("blue", "icosahedron", "high", "Icosahedron"),
}

_PAPER_COUNTS = {  # (train, test) videos, paper Table III
    "ball_single": (30030, 2800),
    "ball_double": (22860, 1881),
    "ball_triple": (20720, 2570),
    "ball_quintuple": (20000, 1696),
    "cube_single": (21860, 1889),
    "cube_double": (32870, 1500),
    "cube_triple": (27800, 2311),
    "cube_quintuple": (21610, 2180),
    "foam_single": (19450, 2163),
    "foam_double": (20440, 2134),
    "foam_triple": (20838, 2100),
    "foam_quintuple": (21430, 2129),
    "icosahedron_single": (21670, 2697),
    "icosahedron_double": (24980, 2379),
    "icosahedron_triple": (21430, 3150),
    "icosahedron_quintuple": (22070, 1661),
    "icosahedron_quintuple_static": (25360, 3392),
    "ball_green_single": (21540, 1660),
}


def _build_table() -> dict[str, Subset]:
  table = {}
  for name, (train, test) in _PAPER_COUNTS.items():
    if name == "ball_green_single":
      obj, background = "ball", "single"
      color, shape, friction, object_folder = "green", "sphere", "low", "Ball_Green"
    else:
      obj, background = name.split("_", 1)
      color, shape, friction, object_folder = _TARGETS[obj]
    background_folder, count = _BACKGROUND_FOLDERS[background]
    kind = "none" if count == 0 else (
        "cube" if background == "quintuple_static" else "ball")
    table[name] = Subset(name, obj, color, shape, friction, background, count,
                         kind, object_folder, background_folder, train, test)
  return table


SUBSETS: dict[str, Subset] = _build_table()
SUBSET_NAMES: tuple[str, ...] = tuple(SUBSETS)

# Background objects' colour: distinct from every target colour, so the colour
# tracker must ignore them, as on the real plate.
BACKGROUND_COLOR = "yellow"


def get_subset(name: str) -> Subset:
  """Returns the subset called `name`, or raises naming the 18 that exist."""
  try:
    return SUBSETS[name]
  except KeyError:
    raise ValueError(
        f"unknown subset {name!r}; expected one of: {', '.join(SUBSET_NAMES)}"
    ) from None


def parse_subsets(spec: str) -> tuple[Subset, ...]:
  """Parses "all" or a comma-separated list of subset names."""
  if spec.strip() == "all":
    return tuple(SUBSETS.values())
  names = [n.strip() for n in spec.split(",") if n.strip()]
  if not names:
    raise ValueError("no subsets given; use 'all' or NAME,NAME")
  return tuple(get_subset(n) for n in names)


def main(argv: list[str] | None = None) -> int:
  """`python -m tfds_cloudgripper subsets`: prints the table."""
  argparse.ArgumentParser(prog="python -m tfds_cloudgripper subsets",
                          description="The 18 sub-datasets and their attributes.").parse_args(argv)
  print(f"{'name':30s} {'object':12s} {'color':6s} {'friction':8s} "
        f"{'background':10s} {'release folders':29s} paper train/test")
  for s in SUBSETS.values():
    print(f"{s.name:30s} {s.object:12s} {s.color:6s} {s.friction:8s} "
          f"{s.background_count} x {s.background_kind:6s} "
          f"{s.object_folder + '/' + s.background_folder:29s} {s.paper_train}/{s.paper_test}")
  return 0

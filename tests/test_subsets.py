"""The subset table is the one source of truth for the 18 sub-datasets."""

import pytest

from tfds_cloudgripper import subsets

EXPECTED = [
    "ball_single",
    "ball_double",
    "ball_triple",
    "ball_quintuple",
    "cube_single",
    "cube_double",
    "cube_triple",
    "cube_quintuple",
    "foam_single",
    "foam_double",
    "foam_triple",
    "foam_quintuple",
    "icosahedron_single",
    "icosahedron_double",
    "icosahedron_triple",
    "icosahedron_quintuple",
    "icosahedron_quintuple_static",
    "ball_green_single",
]


def test_exactly_the_18_paper_subsets_in_order():
  assert list(subsets.SUBSET_NAMES) == EXPECTED


def test_controlled_pairs_differ_in_one_attribute():
  s = subsets.SUBSETS
  # Friction: red ball vs foam, same shape and colour.
  assert (s["ball_single"].shape, s["ball_single"].color) == (s["foam_single"].shape,
                                                              s["foam_single"].color)
  assert s["ball_single"].friction != s["foam_single"].friction
  # Shape: cube vs icosahedron, same material (friction) and colour.
  assert s["cube_single"].shape != s["icosahedron_single"].shape
  assert s["cube_single"].color == s["icosahedron_single"].color
  # Colour: red vs green ball.
  assert s["ball_single"].color != s["ball_green_single"].color
  assert s["ball_single"].friction == s["ball_green_single"].friction
  # Background dynamics: four balls vs four cubes.
  dynamic, static = s["icosahedron_quintuple"], s["icosahedron_quintuple_static"]
  assert dynamic.background_count == static.background_count == 4
  assert (dynamic.background_kind, static.background_kind) == ("ball", "cube")


def test_background_counts_and_paper_totals():
  counts = {b: subsets.SUBSETS[f"ball_{b}"].background_count
            for b in ("single", "double", "triple", "quintuple")}
  assert counts == {"single": 0, "double": 1, "triple": 2, "quintuple": 4}
  assert subsets.SUBSETS["ball_single"].paper_train == 30030
  assert sum(s.paper_test for s in subsets.SUBSETS.values()) == 40292


def test_release_folders_are_unique():
  folders = {(s.object_folder, s.background_folder) for s in subsets.SUBSETS.values()}
  assert len(folders) == 18


def test_background_colour_differs_from_every_target():
  assert subsets.BACKGROUND_COLOR not in {s.color for s in subsets.SUBSETS.values()}


def test_parse_subsets():
  assert len(subsets.parse_subsets("all")) == 18
  assert [s.name for s in subsets.parse_subsets("cube_single, ball_double")] == [
      "cube_single", "ball_double"]
  with pytest.raises(ValueError, match=r"unknown subset 'ball_sngle'.*ball_single"):
    subsets.parse_subsets("ball_sngle")
  with pytest.raises(ValueError, match="no subsets"):
    subsets.parse_subsets(" , ")

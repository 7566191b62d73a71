"""Finding recordings and mapping release folders onto the 18 subsets."""

from pathlib import Path

import pytest

from tfds_cloudgripper import layout
from tfds_cloudgripper.subsets import SUBSET_NAMES, SUBSETS


def _touch_recording(robot: Path, index: int, test: bool = False, position: bool = True):
  base = robot / "Test" if test else robot
  for sub, ext in (("Video", "mp4"), ("Bottom_Video", "mp4")):
    (base / sub).mkdir(parents=True, exist_ok=True)
    (base / sub / f"video_{index}.{ext}").write_bytes(b"")
  if position:
    (base / "Position").mkdir(parents=True, exist_ok=True)
    (base / "Position" / f"video_{index}.txt").write_text("")


def test_default_map_finds_every_subsets_simulator_folders(tmp_path):
  for s in SUBSETS.values():
    _touch_recording(tmp_path / s.object_folder / s.background_folder / "s1" / "robotCR01", 0)
  for name, s in SUBSETS.items():
    folders = layout.match_folders(tmp_path, name)
    assert folders == [tmp_path / s.object_folder / s.background_folder], name


@pytest.mark.parametrize("folder,subset", [
    ("ball/quintuple", "ball_quintuple"),
    ("Ball/Quadruple_dynamic", "ball_quintuple"),
    ("Icosahedron/Quintuple_Static", "icosahedron_quintuple_static"),
    ("ICOSAHEDRON/quadruple-static", "icosahedron_quintuple_static"),
    ("Green_Ball/Single", "ball_green_single"),
    ("Ball_G/Single", "ball_green_single"),
    ("Red_Ball/Double", "ball_double"),
])
def test_default_map_knows_aliases_case_insensitively(tmp_path, folder, subset):
  (tmp_path / folder).mkdir(parents=True)
  assert layout.match_folders(tmp_path, subset) == [tmp_path / folder]
  others = [n for n in SUBSET_NAMES if n != subset]
  for other in others:  # and feeds no other subset
    with pytest.raises(layout.LayoutError):
      layout.match_folders(tmp_path, other)


def test_static_and_green_folders_do_not_leak_into_their_neighbours(tmp_path):
  for folder in ("Ball/Single", "Ball_Green/Single", "Icosahedron/Quadruple",
                 "Icosahedron/Quadruple_static"):
    (tmp_path / folder).mkdir(parents=True)
  assert layout.match_folders(tmp_path, "ball_single") == [tmp_path / "Ball/Single"]
  assert layout.match_folders(tmp_path, "icosahedron_quintuple") == [
      tmp_path / "Icosahedron/Quadruple"]


def test_empty_match_lists_the_folders_found(tmp_path):
  (tmp_path / "Ball" / "Single").mkdir(parents=True)
  (tmp_path / "Cube" / "Weird").mkdir(parents=True)
  with pytest.raises(layout.LayoutError) as err:
    layout.match_folders(tmp_path, "cube_double")
  message = str(err.value)
  assert "Ball/Single" in message and "Cube/Weird" in message and "cube_double" in message
  assert layout.FOLDER_MAP_ENV in message


def test_missing_root_is_a_clear_error(tmp_path):
  with pytest.raises(layout.LayoutError, match="does not exist"):
    layout.find_recordings(tmp_path / "nope", "ball_single")


def test_yaml_override_replaces_only_the_named_subsets(tmp_path):
  (tmp_path / "raw" / "Cube" / "Weird").mkdir(parents=True)
  (tmp_path / "raw" / "Ball" / "Single").mkdir(parents=True)
  spec = tmp_path / "map.yaml"
  spec.write_text("cube_double: Cube/We*\nball_triple: [Ball/Single]\n")
  folder_map = layout.load_folder_map(spec)
  assert layout.match_folders(tmp_path / "raw", "cube_double", folder_map) == [
      tmp_path / "raw" / "Cube" / "Weird"]
  assert layout.match_folders(tmp_path / "raw", "ball_triple", folder_map) == [
      tmp_path / "raw" / "Ball" / "Single"]
  assert folder_map["ball_single"] == layout.default_folder_map()["ball_single"]


def test_env_var_points_at_the_yaml_override(tmp_path, monkeypatch):
  spec = tmp_path / "map.yaml"
  spec.write_text("foam_single: Foamy/One\n")
  monkeypatch.setenv(layout.FOLDER_MAP_ENV, str(spec))
  assert layout.resolve_folder_map()["foam_single"] == ("Foamy/One",)
  other = tmp_path / "other.yaml"
  other.write_text("foam_single: Foam2/One\n")
  assert layout.resolve_folder_map(other)["foam_single"] == ("Foam2/One",)  # explicit wins
  monkeypatch.delenv(layout.FOLDER_MAP_ENV)
  assert layout.resolve_folder_map() == layout.default_folder_map()


@pytest.mark.parametrize("text,problem", [
    ("ball_sngle: Ball/Single\n", "unknown subset 'ball_sngle'"),
    ("ball_single: BallSingle\n", "not 'Object/Background'"),
    ("ball_single: []\n", "non-empty list"),
    ("- Ball/Single\n", "non-empty mapping"),
    ("ball_single: [unclosed\n", "cannot read"),
])
def test_bad_yaml_names_the_file_and_problem(tmp_path, text, problem):
  spec = tmp_path / "map.yaml"
  spec.write_text(text)
  with pytest.raises(layout.LayoutError, match=problem) as err:
    layout.load_folder_map(spec)
  assert str(spec) in str(err.value)


def test_find_recordings_splits_and_orders_by_index(tmp_path):
  robot = tmp_path / "Ball" / "Single" / "20230817_2" / "robotCR19"
  for i in (10, 2, 1):
    _touch_recording(robot, i)
  _touch_recording(robot, 11, test=True, position=False)
  other = tmp_path / "Ball" / "Single" / "20230901" / "robotCR03"
  _touch_recording(other, 0)
  recs = layout.find_recordings(tmp_path, "ball_single")
  assert [r.id for r in recs] == [
      "Ball/Single/20230817_2/robotCR19/Video/video_1.mp4",
      "Ball/Single/20230817_2/robotCR19/Video/video_2.mp4",
      "Ball/Single/20230817_2/robotCR19/Video/video_10.mp4",
      "Ball/Single/20230817_2/robotCR19/Test/Video/video_11.mp4",
      "Ball/Single/20230901/robotCR03/Video/video_0.mp4",
  ]
  assert [r.split for r in recs] == ["train"] * 3 + ["test", "train"]
  test = recs[3]
  assert test.bottom == robot / "Test" / "Bottom_Video" / "video_11.mp4"
  assert test.position == robot / "Test" / "Position" / "video_11.txt"
  assert not test.position.exists()  # listed anyway: the builder reports it
  assert (test.object, test.background, test.session, test.robot) == (
      "Ball", "Single", "20230817_2", "robotCR19")


def test_matched_folder_without_videos_is_a_clear_error(tmp_path):
  (tmp_path / "Foam" / "Triple" / "s" / "robotCR01" / "Position").mkdir(parents=True)
  with pytest.raises(layout.LayoutError, match=r"Foam/Triple.*hold no"):
    layout.find_recordings(tmp_path, "foam_triple")

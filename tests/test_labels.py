"""The label rule and the Position-file parser."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from tfds_cloudgripper.labels import PositionFileError, occupancy_grid, read_position_file


def test_grid_cells_follow_row_and_column_scaling():
  # 480x640 bottom frame: a cell is 40 px high and 40 px wide.
  traj = np.array([[0, 0], [999, 999], [41, 81], [999, 999], [479, 639]], np.float32)
  grid = occupancy_grid(traj, (480, 640))
  assert grid.shape == (12, 16) and grid.dtype == np.float32
  expected = np.zeros((12, 16), np.float32)
  expected[0, 0] = expected[1, 2] = expected[11, 15] = 1.0
  np.testing.assert_array_equal(grid, expected)  # odd points (999s) skipped by stride 2


def test_border_and_slightly_outside_points_are_clipped_into_the_grid():
  traj = np.array([[480, 640], [-0.5, -2.0], [480, 0]], np.float32)
  grid = occupancy_grid(traj, (480, 640), stride=1)
  assert grid[11, 15] == 1 and grid[0, 0] == 1 and grid[11, 0] == 1
  assert grid.sum() == 3


def test_grid_normalises_by_the_given_bottom_size_not_480x640():
  traj = np.array([[60, 80]], np.float32)  # the centre of a 120x160 frame
  np.testing.assert_array_equal(np.argwhere(occupancy_grid(traj, (120, 160))), [[6, 8]])
  np.testing.assert_array_equal(np.argwhere(occupancy_grid(traj, (480, 640))), [[1, 2]])


def test_grid_matches_the_reference_16x12_grid_transposed():
  rng = np.random.default_rng(0)
  traj = rng.uniform([0, 0], [480, 640], size=(50, 2)).astype(np.float32)
  reference = np.zeros((16, 12), np.float32)  # the reference's (column, row) layout
  for row, col in traj[::2]:
    reference[min(int(col / 640 * 16), 15), min(int(row / 480 * 12), 11)] = 1
  np.testing.assert_array_equal(occupancy_grid(traj, (480, 640)), reference.T)


@settings(max_examples=50, deadline=None)
@given(st.lists(st.tuples(st.floats(0, 480), st.floats(0, 640)), min_size=1, max_size=60))
def test_grid_marks_at_least_one_and_at_most_the_kept_points(points):
  grid = occupancy_grid(np.array(points, np.float32), (480, 640))
  assert 1 <= grid.sum() <= len(points[::2])
  assert set(np.unique(grid)) <= {0.0, 1.0}


@pytest.mark.parametrize("bad", [np.zeros((5, 3)), np.zeros((0, 2)), np.array([[np.nan, 1.0]])])
def test_grid_rejects_bad_trajectories(bad):
  with pytest.raises(ValueError):
    occupancy_grid(bad, (480, 640))


def test_read_position_file_parses_numpy_prints(tmp_path):
  path = tmp_path / "video_3.txt"
  path.write_text("[231. 418.]\n[ 12.5 300. ]\n[1.2e+02 3.0e+01]\n\n")
  np.testing.assert_allclose(read_position_file(path),
                             [[231, 418], [12.5, 300], [120, 30]])
  assert read_position_file(path).dtype == np.float32


@pytest.mark.parametrize("text,problem", [
    ("[231. 418.]\n[abc 1.]\n", ":2: expected two numbers"),
    ("[231. 418. 3.]\n", ":1: expected two numbers"),
    ("[nan 418.]\n", ":1: non-finite"),
    ("\n\n", "no points"),
])
def test_read_position_file_names_the_file_and_line(tmp_path, text, problem):
  path = tmp_path / "video_7.txt"
  path.write_text(text)
  with pytest.raises(PositionFileError, match=problem) as err:
    read_position_file(path)
  assert str(path) in str(err.value)


def test_read_position_file_missing_file_is_a_position_error(tmp_path):
  with pytest.raises(PositionFileError, match=r"video_9\.txt"):
    read_position_file(tmp_path / "video_9.txt")

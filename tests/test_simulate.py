"""The simulator writes the released layout, deterministically, with physics that differ by subset."""

import dataclasses
import os
import re
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from tfds_cloudgripper import labels, layout, simulate, tracking
from tfds_cloudgripper.sim import physics, render
from tfds_cloudgripper.subsets import SUBSETS

TOP, BOTTOM = (128, 72), (160, 120)
SUBS = (SUBSETS["ball_single"], SUBSETS["icosahedron_quintuple_static"])
LINE = re.compile(r"^\[ *\d+(\.\d*)? +\d+(\.\d*)? *\]$")


@pytest.fixture(scope="module")
def written(tmp_path_factory):
  out = tmp_path_factory.mktemp("sim")
  paths = simulate.simulate_dataset(out, SUBS, n_train=2, n_test=1, seed=7, top_size=TOP,
                                    bottom_size=BOTTOM, progress=False)
  return out, paths


def test_layout_is_the_released_one(written):
  out, paths = written
  expected = []
  for sub, robot in ((SUBS[0], "robotCR01"), (SUBS[1], "robotCR17")):
    base = f"{sub.object_folder}/{sub.background_folder}/20231201/{robot}"
    expected += [f"{base}/Video/video_0.mp4", f"{base}/Video/video_1.mp4",
                 f"{base}/Test/Video/video_2.mp4"]
  assert [p.relative_to(out).as_posix() for p in paths] == expected
  files = sorted(p.relative_to(out).as_posix() for p in out.rglob("*") if p.is_file())
  assert len(files) == 18  # 6 recordings x (top, bottom, position); no temporary files left
  for p in paths:
    stem = p.stem
    base = p.parent.parent
    assert (base / "Bottom_Video" / f"{stem}.mp4").is_file()
    assert (base / "Position" / f"{stem}.txt").is_file()


@pytest.mark.parametrize("camera,size", [("Video", TOP), ("Bottom_Video", BOTTOM)])
def test_videos_are_50_frames_at_5_fps(written, camera, size):
  _, paths = written
  for p in paths:
    video = p.parent.parent / camera / p.name
    cap = cv2.VideoCapture(str(video))
    assert cap.get(cv2.CAP_PROP_FPS) == pytest.approx(5.0)
    cap.release()
    frames = tracking.read_video(video)
    assert frames.shape == (50, size[1], size[0], 3)


def test_position_files_parse_and_lie_in_the_bottom_frame(written):
  _, paths = written
  for p in paths:
    position = p.parent.parent / "Position" / f"{p.stem}.txt"
    lines = position.read_text().splitlines()
    assert len(lines) == 50 and all(LINE.match(line) for line in lines), lines[:3]
    pts = labels.read_position_file(position)
    assert pts.shape == (50, 2)
    assert np.all(pts >= 0) and np.all(pts[:, 0] < BOTTOM[1]) and np.all(pts[:, 1] < BOTTOM[0])


def test_builder_layout_finds_train_and_test(written):
  out, _ = written
  for sub in SUBS:
    recs = layout.find_recordings(out, sub.name)
    assert [r.split for r in recs] == ["train", "train", "test"]
    assert all(r.bottom.is_file() and r.position.is_file() for r in recs)


def test_same_seed_same_output_across_runs_and_workers(written, tmp_path):
  out, paths = written
  again = simulate.simulate_dataset(tmp_path, SUBS, n_train=2, n_test=1, seed=7, top_size=TOP,
                                    bottom_size=BOTTOM, workers=2, progress=False)
  assert [p.relative_to(tmp_path) for p in again] == [p.relative_to(out) for p in paths]
  for a, b in zip(paths, again, strict=True):
    for camera in ("Video", "Bottom_Video"):
      np.testing.assert_array_equal(tracking.read_video(a.parent.parent / camera / a.name),
                                    tracking.read_video(b.parent.parent / camera / b.name))
    pos = f"Position/{a.stem}.txt"
    assert (a.parent.parent / pos).read_bytes() == (b.parent.parent / pos).read_bytes()


def test_other_seed_other_recording():
  a = simulate.simulate_recording(SUBS[0], 0, 0, TOP, BOTTOM)
  b = simulate.simulate_recording(SUBS[0], 1, 0, TOP, BOTTOM)
  assert not np.array_equal(a.positions, b.positions)


def test_rerun_completes_a_killed_run_identically(written, tmp_path):
  out, paths = written
  simulate.simulate_dataset(tmp_path, SUBS[:1], 2, 1, 7, TOP, BOTTOM, progress=False)
  victim = tmp_path / paths[1].relative_to(out).parent.parent / "Position" / "video_1.txt"
  reference = victim.read_bytes()
  victim.unlink()  # as if killed before the Position file (written last) landed
  simulate.simulate_dataset(tmp_path, SUBS[:1], 2, 1, 7, TOP, BOTTOM, progress=False)
  assert victim.read_bytes() == reference


def _path_mm(xy: np.ndarray) -> np.ndarray:
  """(T, K, 2) -> (K,) path length of each object."""
  return np.linalg.norm(np.diff(xy, axis=0), axis=-1).sum(0)


def _trajectories(name: str, n: int = 8):
  sub = SUBSETS[name]
  return [physics.simulate(sub, simulate.recording_rng(0, sub, i)) for i in range(n)]


def test_rolling_ball_travels_further_than_foam():
  ball = np.mean([_path_mm(t.xy)[0] for t in _trajectories("ball_single")])
  foam = np.mean([_path_mm(t.xy)[0] for t in _trajectories("foam_single")])
  assert ball > 2 * foam, (ball, foam)


def test_rolling_ball_bounces_off_walls():
  # A velocity component that flips sign next to the wall it was heading for, with the
  # gripper nowhere near: a bounce.
  bounces = 0
  for traj in _trajectories("ball_single"):
    xy, r = traj.xy[:, 0], traj.objects[0].radius
    for t in range(1, len(xy) - 1):
      v1, v2 = xy[t] - xy[t - 1], xy[t + 1] - xy[t]
      far = np.linalg.norm(traj.gripper[t, :2] - xy[t]) > r + 40
      for k in range(2):
        gap = (physics.WORKSPACE_MM - xy[t, k] if v1[k] > 0 else xy[t, k]) - r
        if far and v1[k] * v2[k] < 0 and min(abs(v1[k]), abs(v2[k])) > 2.0 and (
            gap < abs(v1[k]) + abs(v2[k])):
          bounces += 1
  assert bounces >= 2


def test_background_cubes_move_less_than_background_balls():
  balls = np.mean([_path_mm(t.xy)[1:].mean() for t in _trajectories("icosahedron_quintuple")])
  cubes = np.mean([_path_mm(t.xy)[1:].mean() for t in _trajectories(
      "icosahedron_quintuple_static")])
  assert cubes < balls / 2, (cubes, balls)


def test_pushes_hit_the_target_and_everything_stays_on_the_plate():
  for name in ("cube_single", "icosahedron_single", "foam_quintuple"):
    trajs = _trajectories(name, 6)
    moved = [_path_mm(t.xy)[0] for t in trajs]
    assert np.median(moved) > 20.0, (name, moved)
    for t in trajs:
      assert np.all(t.xy >= 0) and np.all(t.xy <= physics.WORKSPACE_MM)


def test_with_two_background_objects_each_recording_draws_its_target_share():
  # The real Triple rates spread wider than per-push chance gives: some recordings push
  # mostly the target, some mostly the others (docs/simulator.md).
  rng = np.random.default_rng(0)
  shares = np.array([physics._target_share(2, rng) for _ in range(4000)])
  assert abs(shares.mean() - physics.TARGET_AIM_PROBABILITY[2]) < 0.02
  assert 0.05 < np.mean(shares < 0.5) < 0.3 and np.mean(shares > 0.95) > 0.2
  for others in (0, 1, 4):  # no draw: these subsets' recordings stay as they were
    state = rng.bit_generator.state
    assert physics._target_share(others, rng) == physics.TARGET_AIM_PROBABILITY.get(others, 1.0)
    assert rng.bit_generator.state == state


def test_bottom_view_shows_the_gripper_only_on_the_plate():
  rec = simulate.simulate_recording(SUBSETS["ball_single"], 3, 0, TOP, BOTTOM)
  down = rec.trajectory.gripper_down
  assert down.any() and not down.all()
  # The fingers are near-black: count such pixels, frame by frame.
  dark = np.array([(f.max(-1) < 30).sum() for f in rec.bottom])
  assert dark[down].min() > 3 * max(1, dark[~down].max())


def test_cli_writes_recordings_and_preview(tmp_path, capsys):
  preview = tmp_path / "sheet.png"
  rc = simulate.main(["--out", str(tmp_path / "raw"), "--subsets", "foam_single,cube_double",
                      "--train", "1", "--test", "1", "--seed", "3", "--top-size", "64x36",
                      "--bottom-size", "80x60", "--preview", str(preview), "--quiet"])
  assert rc == 0
  assert "wrote 4 recordings" in capsys.readouterr().out
  assert (tmp_path / "raw/Cube/Double/20231201/robotCR06/Test/Position/video_1.txt").is_file()
  sheet = cv2.imread(str(preview))
  assert sheet is not None and sheet.shape[0] > 100 and sheet.std() > 10


def test_cli_rejects_bad_input(tmp_path, capsys):
  assert simulate.main(["--out", str(tmp_path), "--subsets", "nope", "--train", "1",
                        "--test", "0"]) == 2
  assert "unknown subset 'nope'" in capsys.readouterr().err
  with pytest.raises(SystemExit):
    simulate.main(["--out", str(tmp_path), "--train", "1", "--test", "0", "--top-size", "big"])
  with pytest.raises(ValueError, match="even integers"):
    simulate.simulate_dataset(tmp_path, SUBS, 1, 0, 0, top_size=(127, 72))


_PLAIN_SCRIPT = """
from tfds_cloudgripper.simulate import simulate_dataset
from tfds_cloudgripper.subsets import get_subset

paths = simulate_dataset("raw", [get_subset("ball_single")], 3, 1, seed=0, top_size=(64, 36),
                         bottom_size=(80, 60), workers=2, progress=False)
print(len(paths))
"""


@pytest.mark.parametrize("how", ["plain script", "python -m"])
def test_worker_processes_from_a_plain_script_and_the_cli(how, tmp_path):
  # No `if __name__ == "__main__":` guard: spawned workers used to re-run the script
  # (BrokenProcessPool); the CLI run with -m hands its workers functions of __main__.
  (tmp_path / "sim.py").write_text(_PLAIN_SCRIPT)
  argv = ([sys.executable, "sim.py"] if how == "plain script" else
          [sys.executable, "-m", "tfds_cloudgripper.simulate", "--out", "raw", "--subsets",
           "ball_single", "--train", "3", "--test", "1", "--seed", "0", "--top-size", "64x36",
           "--bottom-size", "80x60", "--workers", "2", "--quiet"])
  env = {**os.environ, "PYTHONPATH": str(Path(simulate.__file__).parents[1])}
  proc = subprocess.run(argv, cwd=tmp_path, env=env, capture_output=True, text=True, timeout=120)
  assert proc.returncode == 0, proc.stderr[-3000:]
  if how == "plain script":
    assert proc.stdout.strip() == "4"
  else:
    assert "wrote 4 recordings" in proc.stdout
  # The same recordings as one process writes.
  one = tmp_path / "one"
  simulate.simulate_dataset(one, [SUBSETS["ball_single"]], 3, 1, seed=0, top_size=(64, 36),
                            bottom_size=(80, 60), progress=False)
  for path in sorted(one.rglob("*.txt")):
    assert (tmp_path / "raw" / path.relative_to(one)).read_text() == path.read_text()


def test_unoccluded_targets_read_their_occlusion_thresholds():
  # The authors' formula takes the threshold as the whole target's area: a fully visible
  # ball must cover about 7000 px at 1280x720 wherever it is on the plate (so a higher
  # rate means hidden, not small or far), and every target must read about 0 unhidden.
  for name in ("ball_single", "foam_single", "cube_single", "icosahedron_single"):
    sub = SUBSETS[name]
    rng = simulate.recording_rng(0, sub, 0)
    traj = physics.simulate(sub, rng)
    away = traj.gripper.copy()
    away[:, 0], away[:, 3] = -5000.0, 500.0  # out of the camera's view
    traj = dataclasses.replace(traj, gripper=away)
    frames = np.stack([top for top, _ in render.render_recording(traj, (640, 360), (32, 24), rng)])
    areas = 4 * np.array([tracking.color_mask(f, sub.color).sum() for f in frames])
    threshold = tracking.OCCLUSION_THRESHOLDS[sub.object].px
    assert tracking.occlusion_rate(frames, sub.color, object_name=sub.object) < 0.02, name
    if name == "ball_single":
      assert np.all(np.abs(areas / threshold - 1) < 0.15), (areas.min(), areas.max())
      assert abs(np.median(areas) / threshold - 1) < 0.1, np.median(areas)

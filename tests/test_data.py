"""Input pipeline: order, sharding over processes, resume, workers, padding, preparation."""

from __future__ import annotations

import numpy as np
import pytest

from tfds_cloudgripper.simulate import simulate_dataset
from tfds_cloudgripper.subsets import get_subset
from vot_jax import data

SIZE = 32  # frame side for these tests: the pipeline does not care about the model


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
  """ball_single, 11 train and 5 test recordings, prepared at 32 px."""
  tmp = tmp_path_factory.mktemp("data")
  raw, data_dir = tmp / "raw", tmp / "prepared"
  simulate_dataset(raw, [get_subset("ball_single")], n_train=11, n_test=5, seed=0,
                   top_size=(64, 36), bottom_size=(160, 120), progress=False)
  data.build_if_missing("ball_single", image_size=SIZE, data_dir=str(data_dir),
                        manual_dir=str(raw))
  train = data.open_split("ball_single", "train", image_size=SIZE, data_dir=str(data_dir))
  test = data.open_split("ball_single", "test", image_size=SIZE, data_dir=str(data_dir))
  return {"raw": raw, "data_dir": data_dir, "train": train, "test": test}


def _stream(source, **kw) -> list[dict[str, np.ndarray]]:
  it = data.train_batches(source, **kw)
  try:
    return list(it)
  finally:
    it.close()


def test_epoch_order_is_a_seeded_permutation_per_epoch():
  order = data.epoch_order(10, seed=3)
  e0 = [order[i] for i in range(10)]
  e1 = [order[10 + i] for i in range(10)]
  assert sorted(e0) == sorted(e1) == list(range(10))
  assert e0 != e1
  again = data.epoch_order(10, seed=3)
  assert [again[i] for i in range(10)] == e0
  assert [data.epoch_order(10, seed=4)[i] for i in range(10)] != e0


def test_process_slices_make_up_each_global_batch():
  indices = np.arange(12)
  parts = [data.process_slice(indices, 6, p, 2) for p in range(2)]
  np.testing.assert_array_equal(parts[0], [[0, 1, 2], [6, 7, 8]])
  np.testing.assert_array_equal(parts[1], [[3, 4, 5], [9, 10, 11]])
  with pytest.raises(ValueError, match="does not split over 4 processes"):
    data.process_slice(indices, 6, 0, 4)


def test_global_batches_do_not_depend_on_process_count(dataset):
  kw = dict(num_examples=11, global_batch=4, epochs=3, seed=7)
  one = data.TrainSource(dataset["train"], **kw)
  two = [data.TrainSource(dataset["train"], process_index=p, process_count=2, **kw)
         for p in range(2)]
  rows = [one.record_index(r) for r in range(len(one))]
  merged = []
  for b in range(len(one) // 4):  # each global batch: process 0's 2 rows, then process 1's
    for t in two:
      merged += [t.record_index(2 * b + j) for j in range(2)]
  assert rows == merged
  assert len(one) == 3 * 2 * 4  # 2 full batches per epoch, the remainder of 11 dropped
  for e in range(3):
    epoch = rows[8 * e: 8 * (e + 1)]
    assert len(set(epoch)) == 8 and set(epoch) <= set(range(11))


def test_batches_hold_model_inputs(dataset):
  batch = next(data.train_batches(dataset["train"], global_batch=4, epochs=1, seed=0,
                                  start=data.DataState()))
  assert set(batch) == {"video", "label"}
  assert batch["video"].shape == (4, 25, SIZE, SIZE, 3) and batch["video"].dtype == np.uint8
  assert batch["label"].shape == (4, 12, 16) and batch["label"].dtype == np.float32
  assert set(np.unique(batch["label"])) <= {0.0, 1.0}


def test_resume_from_data_state_sees_the_same_batches(dataset):
  kw = dict(global_batch=4, epochs=3, seed=1)
  full = _stream(dataset["train"], start=data.DataState(), **kw)
  assert len(full) == 6
  tail = _stream(dataset["train"], start=data.DataState(epoch=1, batch=1), **kw)
  assert len(tail) == 3
  for a, b in zip(full[3:], tail, strict=True):
    np.testing.assert_array_equal(a["video"], b["video"])
    np.testing.assert_array_equal(a["label"], b["label"])


def test_worker_processes_give_identical_batches(dataset):
  kw = dict(global_batch=4, epochs=2, seed=5, start=data.DataState(0, 1))
  inline = _stream(dataset["train"], workers=0, **kw)
  pooled = _stream(dataset["train"], workers=2, **kw)
  assert len(inline) == len(pooled) == 3
  for a, b in zip(inline, pooled, strict=True):
    np.testing.assert_array_equal(a["video"], b["video"])


def test_max_train_examples_keeps_the_first_records(dataset):
  stream = data.TrainSource(dataset["train"], num_examples=6, global_batch=2, epochs=2, seed=0)
  used = {stream.record_index(r) for r in range(len(stream))}
  assert used == set(range(6))
  batches = _stream(dataset["train"], global_batch=2, epochs=1, seed=0,
                    start=data.DataState(), max_examples=6)
  first6 = {dataset["train"][i]["video"].tobytes() for i in range(6)}
  assert {v.tobytes() for b in batches for v in b["video"]} == first6
  with pytest.raises(ValueError, match="has only 11"):
    data.num_train_examples(dataset["train"], 12)


def test_eval_batches_pad_and_mask_every_example_once(dataset):
  test = dataset["test"]
  batches = list(data.eval_batches(test, global_batch=4))
  assert [b["video"].shape[0] for b in batches] == [4, 4]
  mask = np.concatenate([b["mask"] for b in batches])
  np.testing.assert_array_equal(mask, [1, 1, 1, 1, 1, 0, 0, 0])
  ids = [bytes(i).decode() for b in batches for i in b["id"]]
  assert ids[:5] == [test[i]["id"].decode() for i in range(5)] and ids[5:] == [""] * 3
  assert not np.concatenate([b["video"] for b in batches])[5:].any()
  # Two processes each read half of every batch; together the same rows.
  halves = [list(data.eval_batches(test, global_batch=4, process_index=p, process_count=2))
            for p in range(2)]
  rows = [bytes(i).decode() for b in range(2) for h in halves for i in h[b]["id"]]
  assert rows == ids


def test_labels_are_the_records_grids_without_decoding_video(dataset):
  kw = {"image_size": SIZE, "data_dir": str(dataset["data_dir"])}
  grids = data.labels("ball_single", "test", **kw)
  test = dataset["test"]
  expected = np.stack([np.asarray(test[i]["label"], np.float32) for i in range(len(test))])
  np.testing.assert_array_equal(grids, expected)
  first = data.labels("ball_single", "train", max_examples=3, **kw)
  np.testing.assert_allclose(data.label_mean("ball_single", max_examples=3, **kw),
                             first.mean(0), rtol=1e-6)
  with pytest.raises(ValueError, match="max_train_examples=999"):
    data.labels("ball_single", "train", max_examples=999, **kw)


def test_opening_missing_data_names_how_to_build_it_and_builds_nothing(dataset, tmp_path):
  empty = tmp_path / "prepared"
  with pytest.raises(data.NotPreparedError) as e:
    data.open_split("ball_single", "train", image_size=SIZE, data_dir=str(empty))
  assert str(e.value).startswith(str(empty / "cloudgripper_push" / "ball_single_s32" / "1.0.0"))
  assert (f"python -m tfds_cloudgripper.build --subset ball_single --image-size {SIZE} "
          f"--data-dir {empty} --manual-dir RAW") in str(e.value)
  with pytest.raises(data.NotPreparedError, match="--manual-dir RAW to train or evaluate"):
    data.label_mean("ball_single", image_size=SIZE, data_dir=str(empty))
  assert not empty.exists()
  # Prepared data is never built again: the raw recordings are not even looked for.
  data.build_if_missing("ball_single", image_size=SIZE, data_dir=str(dataset["data_dir"]),
                        manual_dir=str(tmp_path / "no_raw_here"))

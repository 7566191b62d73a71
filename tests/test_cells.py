"""Cell identities: every setting that changes what a cell computes changes its key (and
its fine-tunes' keys); paths, worker counts and checkpoint intervals do not."""

import copy

import pytest

from vot_jax import cells
from vot_jax import spec as spec_lib

RAW = {
    "name": "t",
    "data": {"data_dir": "d", "simulate": {"subsets": ["ball_single", "ball_double"],
                                           "train": 4, "test": 2}},
    "models": {"preset": "tiny", "variants": {"maxvit": {"lr": 1e-3}, "swin": {}}},
    "training": {"epochs": 2, "batch_size": 4, "workers": 0, "checkpoint_every": 10},
    "experiments": {
        "train": [{"name": "scratch", "subsets": ["ball_single", "ball_double"]},
                  {"name": "tune", "from": "scratch", "subsets": {"ball_single": "ball_double"},
                   "sizes": {"default": [2]}, "epochs": 1}],
        "eval": [{"train": "scratch", "self": True, "pairs": [["ball_single", "ball_double"]]},
                 {"train": "tune", "self": True}],
    },
}


def _derived(records=None):
  records = records or {}
  return lambda variant, subset: {"model": f"{variant}-tiny",
                                  "records": records.get(subset, f"{subset}_s64")}


def _keys(raw, derived=None, base="/a"):
  from pathlib import Path

  s = spec_lib.parse_spec(raw, Path(base))
  ids = cells.train_identities(s, spec_lib.plan(s), derived or _derived())
  return {cell: cells.key(identity) for cell, identity in ids.items()}


def _edited(edit):
  raw = copy.deepcopy(RAW)
  edit(raw)
  return raw


BASE = _keys(RAW)
CELLS = sorted(BASE)


@pytest.mark.parametrize("edit, changed", [
    (lambda r: r["models"]["variants"]["maxvit"].update(lr=2e-3), {"maxvit/"}),
    (lambda r: r["training"].update(epochs=3), {"/scratch/"}),  # and their fine-tunes
    (lambda r: r["experiments"]["train"][1].update(epochs=2), {"/tune/"}),
    (lambda r: r["training"].update(batch_size=2), {"/"}),
    (lambda r: r["training"].update(seed=1), {"/"}),
    (lambda r: r["training"].update(precision="bfloat16"), {"/"}),
    (lambda r: r["models"].update(preset="paper"), {"/"}),
    (lambda r: r["data"]["simulate"].update(seed=1), {"/"}),
    (lambda r: r["data"]["simulate"].update(top_size=[64, 36]), {"/"}),
    (lambda r: r["data"]["simulate"].update(train=5), {"/"}),
    # How, not what: the same cells.
    (lambda r: r["training"].update(workers=2, checkpoint_every=1), set()),
    (lambda r: r["data"]["simulate"].update(workers=4), set()),
    (lambda r: r["data"]["simulate"].update(subsets="all"), set()),
    (lambda r: r["data"].update(data_dir="elsewhere"), set()),
])
def test_what_changes_a_cell_changes_its_key(edit, changed):
  keys = _keys(_edited(edit))
  assert sorted(keys) == CELLS
  # A fine-tune changes with the cell it starts from.
  sources = {"maxvit/tune/ball_double_n2": "maxvit/scratch/ball_single",
             "swin/tune/ball_double_n2": "swin/scratch/ball_single"}
  expected = {c for c in CELLS if any(part in c for part in changed)}
  expected |= {t for t, s in sources.items() if s in expected}
  assert {c for c in CELLS if keys[c] != BASE[c]} == expected


def test_fine_tuning_size_is_a_new_cell_the_rest_is_kept():
  keys = _keys(_edited(lambda r: r["experiments"]["train"][1].update(
      sizes={"default": [2, 3]})))
  assert {c: keys[c] for c in CELLS} == BASE
  assert set(keys) - set(CELLS) == {"maxvit/tune/ball_double_n3", "swin/tune/ball_double_n3"}


def test_derived_facts_are_part_of_the_identity():
  # Other records (e.g. built under another folder map) for one subset: its cells change.
  keys = _keys(RAW, _derived({"ball_double": "ball_double_s64_fm1234"}))
  changed = {c for c in CELLS if keys[c] != BASE[c]}
  assert changed == {"maxvit/scratch/ball_double", "swin/scratch/ball_double",
                     "maxvit/tune/ball_double_n2", "swin/tune/ball_double_n2"}


def test_the_identity_holds_no_path_and_says_what_changed():
  s = spec_lib.parse_spec(RAW)
  identity = cells.train_identities(s, spec_lib.plan(s), _derived())["maxvit/tune/ball_double_n2"]
  assert identity["source"] == BASE["maxvit/scratch/ball_single"]
  assert identity["epochs"] == 1 and identity["lr"] == 1e-3 and identity["max_train_examples"] == 2
  assert not {"workdir", "data_dir", "manual_dir", "init_from", "workers"} & set(identity)
  assert cells.differences({**identity, "epochs": 2, "source": "x"}, identity) == (
      "epochs: 2 -> 1; source: the cell it is fine-tuned from changed")


def test_eval_identity_names_the_trained_cell_and_the_test_records():
  derived = _derived()
  one = cells.eval_identity("k1", "maxvit", "ball_double", derived)
  assert one == {"train": "k1", "test": "ball_double", "records": "ball_double_s64"}
  assert cells.key(one) != cells.key(cells.eval_identity("k2", "maxvit", "ball_double", derived))

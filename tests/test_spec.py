"""Sweep specs: every shipped spec validates; bad keys are named; plans are right."""

from pathlib import Path

import pytest
import yaml

from vot_jax import spec

SWEEPS = Path(__file__).resolve().parents[1] / "sweeps"


@pytest.fixture(autouse=True)
def _real_data_env(monkeypatch, tmp_path):
  """The shipped real-data specs name their raw tree by $CLOUDGRIPPER_MANUAL_DIR."""
  monkeypatch.setenv("CLOUDGRIPPER_MANUAL_DIR", str(tmp_path / "raw"))


def _minimal(**overrides):
  raw = {
      "name": "t",
      "data": {"data_dir": "d", "simulate": {"subsets": "all", "train": 2, "test": 1}},
      "models": {"preset": "tiny", "variants": ["maxvit", "swin"]},
      "training": {"epochs": 3},
      "experiments": {
          "train": [{"name": "scratch", "subsets": ["ball_single", "ball_double"]}],
          "eval": [{"train": "scratch", "self": True,
                    "pairs": [["ball_single", "ball_double"]]}],
      },
      "reports": ["table1"],
  }
  for key, value in overrides.items():
    raw[key] = value
  return raw


@pytest.mark.parametrize("name", ["zero_shot", "finetune", "smoke", "sim_benchmark"])
def test_shipped_specs_validate(name):
  s = spec.load_spec(SWEEPS / f"{name}.yaml")
  p = spec.plan(s)
  assert p.train and p.evals
  assert len({c.id for c in p.train}) == len(p.train)
  assert {e.train for e in p.evals} <= {c.id for c in p.train}


def test_zero_shot_has_every_table_cell():
  s = spec.load_spec(SWEEPS / "zero_shot.yaml")
  p = spec.plan(s)
  assert s.preset == "paper" and s.training["epochs"] == 100
  assert s.variants == {"maxvit": 1e-4, "maxvit2": 1e-4, "swin": 1e-5}
  assert len(p.train) == 3 * 18
  pairs = {(e.train.split("/")[0], e.train.split("/")[-1], e.test) for e in p.evals}
  for variant in s.variants:
    for obj in ("ball", "cube", "foam", "icosahedron"):
      for bg in ("double", "triple", "quintuple"):
        assert (variant, f"{obj}_single", f"{obj}_{bg}") in pairs
    assert (variant, "icosahedron_single", "icosahedron_quintuple_static") in pairs
    for x, y in [("foam_single", "ball_single"), ("cube_single", "icosahedron_single"),
                 ("ball_single", "ball_green_single"),
                 ("icosahedron_quintuple", "icosahedron_quintuple_static")]:
      assert (variant, x, y) in pairs and (variant, y, x) in pairs
  assert len(p.evals) == 3 * (18 + 13 + 8)


def test_sim_benchmark_has_both_maxvits_on_every_table_and_fig5_cell():
  s = spec.load_spec(SWEEPS / "sim_benchmark.yaml")
  p = spec.plan(s)
  assert set(s.variants) == {"maxvit", "maxvit2"} and s.reports == ("table1", "table2", "fig5")
  assert s.data.simulate.train >= 200  # hundreds of recordings per subset
  scratch = [c for c in p.train if not c.source]
  assert len(scratch) == 2 * 18
  finetunes = {(c.variant, c.subset) for c in p.train if c.source}
  assert {v for v, _ in finetunes} == {"maxvit", "maxvit2"} and len(finetunes) == 2 * 4
  pairs = {(e.train.split("/")[0], e.train.split("/")[-1], e.test) for e in p.evals}
  for variant in s.variants:
    assert (variant, "ball_single", "ball_quintuple") in pairs
    assert (variant, "icosahedron_quintuple_static", "icosahedron_quintuple") in pairs


def _eval_pairs(raw):
  return {(e.train, e.test) for e in spec.plan(spec.parse_spec(raw)).evals}


def test_pairs_for_expands_to_the_evaluations_the_reports_read():
  listed = yaml.safe_load((SWEEPS / "zero_shot.yaml").read_text())
  table1 = [[f"{o}_single", f"{o}_{b}"] for o in ("ball", "cube", "foam", "icosahedron")
            for b in ("double", "triple", "quintuple")]
  table1.append(["icosahedron_single", "icosahedron_quintuple_static"])
  table2 = [[x, y] for a, b in [("foam_single", "ball_single"),
                                ("cube_single", "icosahedron_single"),
                                ("ball_single", "ball_green_single"),
                                ("icosahedron_quintuple", "icosahedron_quintuple_static")]
            for x, y in ((a, b), (b, a))]
  written = yaml.safe_load((SWEEPS / "zero_shot.yaml").read_text())
  del written["experiments"]["eval"][0]["pairs_for"]
  written["experiments"]["eval"][0]["pairs"] = table1 + table2
  assert _eval_pairs(listed) == _eval_pairs(written)
  assert len(_eval_pairs(listed)) == 3 * (18 + 13 + 8)
  only_table2 = yaml.safe_load((SWEEPS / "zero_shot.yaml").read_text())
  only_table2["experiments"]["eval"][0].update(self=False, pairs_for=["table2"])
  assert {(t.split("/")[-1], s) for t, s in _eval_pairs(only_table2)} == {
      tuple(p) for p in table2}


def test_pairs_for_fig5_follows_the_fine_tune_groups_subsets():
  raw = _minimal()
  raw["experiments"]["train"].append(
      {"name": "tune", "from": "scratch", "subsets": {"ball_single": "ball_double"},
       "sizes": {"default": [4]}, "epochs": 1})
  raw["experiments"]["eval"] = [{"train": "scratch", "pairs_for": ["fig5"]},
                                {"train": "tune", "self": True}]
  pairs = _eval_pairs(raw)
  assert ("maxvit/scratch/ball_single", "ball_double") in pairs
  assert {s for t, s in pairs if "/scratch/" in t} == {"ball_double"}


@pytest.mark.parametrize("eval_item, message", [
    ({"train": "scratch", "pairs_for": ["table1"]},
     r"eval\[0\]\.pairs_for\[0\]: table1 needs models trained on cube_single, foam_single, "
     r"icosahedron_single, which train group 'scratch' does not train"),
    ({"train": "scratch", "pairs_for": ["fig5"]},
     r"pairs_for\[0\]: fig5 needs a train group fine-tuned from 'scratch'"),
    ({"train": "scratch", "pairs_for": ["table3"]}, r"pairs_for\[0\]: 'table3' is not allowed"),
    ({"train": "scratch", "pairs_for": "table1"}, r"pairs_for: expected a list of reports"),
])
def test_pairs_for_names_what_a_report_cannot_get(eval_item, message):
  raw = _minimal()
  raw["experiments"]["train"][0]["subsets"] = ["ball_single", "ball_double", "ball_triple",
                                               "ball_quintuple", "icosahedron_quintuple_static"]
  raw["experiments"]["eval"] = [eval_item]
  with pytest.raises(spec.SpecError, match=message):
    spec.parse_spec(raw)


def test_finetune_plan_sources_before_fine_tunes():
  p = spec.plan(spec.load_spec(SWEEPS / "finetune.yaml"))
  seen = set()
  for cell in p.train:
    if cell.source:
      assert cell.source in seen
      assert cell.epochs == 10 and cell.max_train_examples is not None
    else:
      assert cell.epochs == 90
    seen.add(cell.id)
  swin_sizes = sorted({c.max_train_examples for c in p.train
                       if c.variant == "swin" and c.source})
  assert swin_sizes[0] == 700 and swin_sizes[-1] == 7000


@pytest.mark.parametrize("mutate, message", [
    (lambda r: r["models"].update(variants=["vit"]), r"models\.variants: 'vit' is not allowed"),
    (lambda r: r["models"].update(preset="huge"), r"models\.preset: 'huge'.*paper, tiny"),
    (lambda r: r["training"].update(epoch=3), r"training\.epoch: unknown key; allowed: epochs"),
    (lambda r: r["training"].update(epochs=0), r"training\.epochs: expected an integer >= 1"),
    (lambda r: r["experiments"]["train"][0].update(subsets=["ball_sngle"]),
     r"experiments\.train\[0\]\.subsets\[0\]: 'ball_sngle' is not allowed"),
    (lambda r: r["experiments"]["eval"][0].update(train="pretrain"),
     r"experiments\.eval\[0\]\.train: 'pretrain'.*scratch"),
    (lambda r: r["experiments"]["eval"][0].update(pairs=[["cube_single", "ball_double"]]),
     r"pairs\[0\]\[0\]: 'cube_single' is not allowed"),
    (lambda r: r["data"].update(manual_dir="raw"), r"data: give exactly one of manual_dir"),
    (lambda r: r["data"]["simulate"].update(subsets=["ball_single"]),
     r"data\.simulate\.subsets: the experiments need ball_double"),
    (lambda r: r.update(report=["table1"]), r"spec\.report: unknown key"),
    (lambda r: r.update(reports=["table3"]), r"reports\[0\]: 'table3'"),
])
def test_bad_specs_name_the_key(mutate, message):
  raw = _minimal()
  mutate(raw)
  with pytest.raises(spec.SpecError, match=message):
    spec.parse_spec(raw)


def test_fine_tune_group_checks(tmp_path):
  raw = _minimal()
  raw["experiments"]["train"].append(
      {"name": "tune", "from": "scratch", "subsets": {"ball_single": "ball_double"},
       "sizes": {"default": [4, 8]}, "epochs": 1})
  raw["experiments"]["eval"].append({"train": "tune", "self": True})
  p = spec.plan(spec.parse_spec(raw))
  tuned = [c for c in p.train if c.source]
  assert [c.id for c in tuned] == ["maxvit/tune/ball_double_n4", "maxvit/tune/ball_double_n8",
                                   "swin/tune/ball_double_n4", "swin/tune/ball_double_n8"]
  assert tuned[0].source == "maxvit/scratch/ball_single"
  assert tuned[0].train_label == "ball_double@4 (from ball_single)"
  raw["experiments"]["train"][1]["from"] = "nope"
  with pytest.raises(spec.SpecError, match=r"train\[1\]\.from: 'nope' is not an earlier"):
    spec.parse_spec(raw)


@pytest.mark.parametrize("tune, message", [
    # A chain (fine-tune of a fine-tune) made plan() raise KeyError.
    ({"from": "tune", "subsets": {"ball_single": "ball_quintuple"}},
     r"train\[2\]\.from: 'tune' is a fine-tuning group; fine-tune from an earlier group "
     r"trained from scratch: scratch"),
    # Two sources onto one target, or a size twice: cells that share an id.
    ({"subsets": {"ball_single": "ball_triple", "ball_double": "ball_triple"}},
     r"train\[2\]\.subsets: ball_single and ball_double both fine-tune on ball_triple"),
    ({"sizes": {"default": [4, 4]}}, r"train\[2\]\.sizes\.maxvit: \[4, 4\] names a size twice"),
])
def test_fine_tune_groups_whose_cells_plan_cannot_name_are_refused(tune, message):
  raw = _minimal()
  group = {"name": "tune", "from": "scratch", "subsets": {"ball_single": "ball_double"},
           "sizes": {"default": [4]}}
  raw["experiments"]["train"] += [group, {**group, "name": "tune2", **tune}]
  with pytest.raises(spec.SpecError, match=message):
    spec.parse_spec(raw)


def test_load_spec_names_the_file(tmp_path):
  path = tmp_path / "bad.yaml"
  path.write_text(yaml.safe_dump(_minimal(models={"variants": []})))
  with pytest.raises(spec.SpecError, match=r"bad\.yaml: models\.variants"):
    spec.load_spec(path)
  path.write_text("data: [unclosed")
  with pytest.raises(spec.SpecError, match=r"bad\.yaml: not valid YAML"):
    spec.load_spec(path)
  with pytest.raises(spec.SpecError, match="cannot read spec"):
    spec.load_spec(tmp_path / "missing.yaml")


def test_relative_paths_resolve_against_the_spec(tmp_path, monkeypatch):
  monkeypatch.setenv("RAW_DIR", "/data/cg")
  raw = _minimal()
  raw["data"] = {"data_dir": "out/tfds", "manual_dir": "${RAW_DIR}/push"}
  s = spec.parse_spec(raw, tmp_path)
  assert s.data.data_dir == str(tmp_path / "out/tfds")
  assert s.data.manual_dir == "/data/cg/push"
  assert not s.simulated


def test_shards_partition_the_plan_and_keep_chains_together():
  p = spec.plan(spec.load_spec(SWEEPS / "finetune.yaml"))
  shards = [p.shard(i, 5) for i in range(5)]
  ids = [c.id for s in shards for c in s.train]
  assert sorted(ids) == sorted(c.id for c in p.train)
  assert sum(len(s.evals) for s in shards) == len(p.evals)
  for s in shards:
    mine = {c.id for c in s.train}
    assert all(c.source in mine for c in s.train if c.source)
  assert [c.id for c in p.shard(2, 5).train] == [c.id for c in shards[2].train]
  with pytest.raises(ValueError):
    p.shard(5, 5)


def test_only_keeps_what_the_matching_cells_need():
  p = spec.plan(spec.load_spec(SWEEPS / "finetune.yaml"))
  sub = p.only("swin/finetune/cube_quintuple_n700")
  assert [c.id for c in sub.train] == ["swin/pretrain/cube_single",
                                       "swin/finetune/cube_quintuple_n700"]
  assert [e.id for e in sub.evals] == ["swin/finetune/cube_quintuple_n700/on/cube_quintuple"]


def test_maxvit2_ref_is_a_variant_a_spec_can_name(tmp_path):
  path = tmp_path / "s.yaml"
  raw = yaml.safe_load((SWEEPS / "smoke.yaml").read_text())
  raw["models"]["variants"] = ["maxvit2_ref"]
  path.write_text(yaml.safe_dump(raw))
  s = spec.load_spec(path)
  assert s.variants == {"maxvit2_ref": 1e-4}
  assert {c.variant for c in spec.plan(s).train} == {"maxvit2_ref"}


def test_importing_spec_loads_no_training_stack():
  import subprocess
  import sys

  code = ("import sys, vot_jax.spec; "
          "print(sorted({m.split('.')[0] for m in sys.modules} & {'jax', 'optax', 'orbax', 'flax'}))")
  out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
  assert out.returncode == 0, out.stderr
  assert out.stdout.strip() == "[]"


@pytest.mark.parametrize("key, value, name, what", [
    ("manual_dir", "${CLOUDGRIPPER_MANUAL_DIR}", "CLOUDGRIPPER_MANUAL_DIR",
     "the raw recordings tree"),
    ("manual_dir", "$NOT_SET_ANYWHERE/push", "NOT_SET_ANYWHERE", "the raw recordings tree"),
    ("data_dir", "~/${NOT_SET_ANYWHERE}", "NOT_SET_ANYWHERE", "the prepared datasets"),
])
def test_an_unset_variable_in_a_path_is_named(monkeypatch, key, value, name, what):
  monkeypatch.delenv("CLOUDGRIPPER_MANUAL_DIR")
  monkeypatch.delenv("NOT_SET_ANYWHERE", raising=False)
  raw = _minimal()
  raw["data"] = {"data_dir": "d", "manual_dir": "raw", key: value}
  with pytest.raises(spec.SpecError,
                     match=rf"data\.{key}: environment variable {name} is not set; set it to {what}"):
    spec.parse_spec(raw)


def test_a_shipped_spec_without_its_variable_fails_naming_it(monkeypatch):
  monkeypatch.delenv("CLOUDGRIPPER_MANUAL_DIR")
  with pytest.raises(spec.SpecError, match=r"zero_shot\.yaml: data\.manual_dir: environment "
                     r"variable CLOUDGRIPPER_MANUAL_DIR is not set"):
    spec.load_spec(SWEEPS / "zero_shot.yaml")

"""Tables and plots from evaluation records, checked against hand-computed GPs; the
report of any valid spec renders from any part of its results."""

import numpy as np
from hypothesis import HealthCheck, assume, example, given, settings
from hypothesis import strategies as st

from tfds_cloudgripper.subsets import SUBSET_NAMES
from vot_jax import report
from vot_jax import spec as spec_lib


def _record(variant, train, test, pe, group="scratch", size=None, source=None):
  return {"variant": variant, "train_group": group, "train_subset": train, "test": test,
          "pe": pe, "finetune_size": size, "source_subset": source}


def _table1_records():
  records = []
  for i, subset in enumerate(report.TABLE1_COLUMNS):
    records.append(_record("maxvit", subset, subset, 10.0 + i))
    single = subset.split("_", 1)[0] + "_single"
    if subset != single:
      records.append(_record("maxvit", single, subset, 100.0 + i))
  return records


def _self_pe(subset):
  return float(len(subset))  # distinct enough, and one value per subset


def _table2_records():
  records = []
  for _, _, _, x, y in report.TABLE2_PAIRS:
    records += [_record("maxvit", x, y, 500.0), _record("maxvit", y, x, 300.0),
                _record("maxvit", x, x, _self_pe(x)), _record("maxvit", y, y, _self_pe(y))]
  return records


def test_table1_pe_and_gp():
  pe = report.pe_lookup(_table1_records(), "scratch")
  cells = report.table1_cells(pe, ["maxvit"])["maxvit"]
  assert cells["ball_single"] == (10.0, None)  # Single has no GP
  # ball_double: own PE 11; the Single model on it 101: GP 90.
  assert cells["ball_double"] == (11.0, 90.0)
  static = report.TABLE1_COLUMNS.index("icosahedron_quintuple_static")
  assert cells["icosahedron_quintuple_static"] == (10.0 + static, 90.0)


def test_table2_gp_is_cross_minus_partner_scratch():
  rows = report.table2_cells(report.pe_lookup(_table2_records(), "scratch"), ["maxvit"])
  # Column X: trained on X tested on Y (500) minus Y on Y; column Y: 300 minus X on X.
  expected = []
  for _, _, _, x, y in report.TABLE2_PAIRS:
    expected += [500.0 - _self_pe(y), 300.0 - _self_pe(x)]
  assert rows["maxvit"] == expected
  assert rows["Average"] == rows["maxvit"]


def test_cross_pairs_are_exactly_what_the_tables_read():
  table1, table2 = report.cross_pairs("table1", {}), report.cross_pairs("table2", {})
  assert len(table1) == 13 and len(table2) == 8
  own = [_record("maxvit", s, s, 10.0) for s in SUBSET_NAMES]
  cross = [_record("maxvit", t, s, 50.0) for t, s in table1 + table2]

  def gps(records):  # every GP of both tables (Table I's Single columns have none)
    pe = report.pe_lookup(records, "scratch")
    table1_gps = [gp for s, (_, gp) in report.table1_cells(pe, ["maxvit"])["maxvit"].items()
                  if not s.endswith("_single")]
    return table1_gps + report.table2_cells(pe, ["maxvit"])["maxvit"]

  assert gps(own + cross) == [40.0] * (13 + 8)
  for dropped in range(len(cross)):  # each one is needed
    assert gps(own + cross[:dropped] + cross[dropped + 1:]).count(None) == 1
  assert report.cross_pairs("fig5", {"ball_single": "ball_quintuple"}) == (
      ("ball_single", "ball_quintuple"),)


def test_missing_cells_are_dashes_and_paper_numbers_are_labelled():
  text = report.table1_markdown([_record("swin", "ball_single", "ball_single", 7.0)],
                                "scratch", ["swin"])
  assert "| VOT-Swin-T | 7/-- | --/-- |" in text
  assert "The paper (real data, paper preset, Table I)" in text
  assert "508/--" in text  # the paper's Swin-T Ball Single


def test_finetune_curves_include_the_pretrained_start():
  records = [_record("maxvit", "ball_single", "ball_quintuple", 900.0),
             _record("maxvit", "ball_quintuple", "ball_quintuple", 700.0, "finetune", 8,
                     "ball_single"),
             _record("maxvit", "ball_quintuple", "ball_quintuple", 800.0, "finetune", 4,
                     "ball_single")]
  curves = report.finetune_curves(records)
  assert curves == {"maxvit": {"ball_quintuple": [(0, 900.0), (4, 800.0), (8, 700.0)]}}


def test_fig5_shows_each_point_with_its_own_skill():
  # The Quintuple model trained from scratch is evaluated on the same subset as the
  # pre-trained Single model (size 0): its skill must not stand beside the Single model's PE.
  records = [dict(_record("maxvit", "ball_single", "ball_quintuple", 2554.0), skill=-0.01),
             dict(_record("maxvit", "ball_quintuple", "ball_quintuple", 2100.0), skill=0.16),
             dict(_record("maxvit", "ball_quintuple", "ball_quintuple", 2385.0, "finetune", 32,
                          "ball_single"), skill=0.09)]
  row = report.fig5_markdown(records).splitlines()[4]
  assert row == "| VOT-MaxViT | ball_quintuple | 0: 2554 (-0.01), 32: 2385 (0.09) |"


def test_finetune_hurts_compares_the_smallest_set_with_the_pretrained_model():
  records = [dict(_record("maxvit", "ball_single", "ball_quintuple", 900.0), skill=0.1),
             dict(_record("maxvit", "ball_quintuple", "ball_quintuple", 500.0), skill=0.5),
             dict(_record("maxvit", "ball_quintuple", "ball_quintuple", 950.0, "finetune", 4,
                          "ball_single"), skill=-0.05),
             dict(_record("maxvit", "ball_quintuple", "ball_quintuple", 700.0, "finetune", 8,
                          "ball_single"), skill=0.2)]
  # (higher, compared, rising, long, skills): the scratch Quintuple model plays no part.
  assert report.finetune_hurts(records) == (1, 1, 0, 1, [0.1, -0.05])


def test_plots_are_written(tmp_path):
  records = _table1_records() + [
      _record("maxvit", "ball_quintuple", "ball_quintuple", 700.0, "finetune", 8, "ball_single")]
  assert report.plot_fig5(records, tmp_path / "fig5.png").stat().st_size > 1000
  assert report.plot_gp_heatmap(records, "scratch", ["maxvit"],
                                tmp_path / "gp.png").stat().st_size > 1000
  rng = np.random.default_rng(0)
  examples = [{"bottom_video": rng.integers(0, 255, (25, 120, 160, 3), dtype=np.uint8),
               "label": (rng.random((12, 16)) > 0.8).astype(np.float32),
               "pred": rng.random((12, 16)).astype(np.float32), "id": "a/b/video_1.mp4"}]
  assert report.plot_predictions(examples, tmp_path / "pred.png").stat().st_size > 1000
  assert report.plot_fig5(records[:3], tmp_path / "none.png") is None


def _scored(variant, train, test, pe, baseline):
  return {**_record(variant, train, test, pe), "train": train, "pe_train_mean": baseline,
          "skill": 1 - pe / baseline}


def test_report_says_in_words_which_cells_do_not_beat_their_constant():
  records = [_scored("maxvit", "ball_single", "ball_single", 600.0, 2000.0),
             _scored("maxvit", "cube_single", "cube_single", 1000.0, 2000.0),
             _scored("maxvit", "ball_single", "ball_double", 2100.0, 2000.0)]
  text = report.learning_markdown(records, "scratch")
  assert "median PE / PE(train mean) 0.40, worst 0.50" in text  # the two self cells
  assert "1 of 3 evaluations do **not** beat" in text
  assert "trained on `ball_single`, tested on `ball_double`: PE 2100, constant 2000" in text
  assert "cube_single`, tested" not in text
  text = report.table1_markdown(records, "scratch", ["maxvit"])
  assert "| VOT-MaxViT | 0.70/-- |" in text  # ball_single's skill; Single has no cross cell
  assert "0.70/-0.05" not in text and "0.50/--" in text  # ball_double has no self cell


def test_learning_curves_plot_against_the_constant(tmp_path):
  curves = {"scratch": {"maxvit/scratch/ball_single": [(4, 2500.0, 2000.0), (8, 900.0, 2000.0)],
                        "maxvit/scratch/cube_single": []}}
  series = {cell: "maxvit" for cell in curves["scratch"]}
  assert report.plot_learning_curves(curves, series, tmp_path / "c.png").stat().st_size > 1000
  assert report.plot_learning_curves({"scratch": {"a": []}}, {"a": "maxvit"},
                                     tmp_path / "none.png") is None


def test_many_learning_curves_are_summarised_per_variant(tmp_path):
  cells = {f"{v}/scratch/s{i}": [(4, 1000.0 + 10 * i, 1000.0), (8, 500.0 + i, 1000.0)]
           for v in ("maxvit", "swin") for i in range(report.MAX_LABELLED_CURVES)}
  cells["swin/scratch/late"] = [(12, 400.0, 1000.0)]
  series = {cell: report.curve_series({"variant": cell.split("/")[0], "finetune_size": None})
            for cell in cells}
  medians = report.median_ratio_curves(cells, series)
  np.testing.assert_allclose(medians["maxvit"], [(4, 1.035, 8), (8, 0.5035, 8)])
  assert medians["swin"][-1] == (12, 0.4, 1)
  two_panels = {"scratch": cells, "again": dict(cells)}
  assert report.plot_learning_curves(two_panels, series, tmp_path / "c.png").stat().st_size > 1000
  tuned = {"maxvit/tune/ball_double_n4": [(2, 900.0, 1000.0)],
           "maxvit/tune/ball_quintuple_n4": [(2, 700.0, 1000.0)],
           "maxvit/tune/ball_double_n16": [(8, 600.0, 1000.0)]}
  sizes = {cell: int(cell.rsplit("_n", 1)[1]) for cell in tuned}
  series = {cell: report.curve_series({"variant": "maxvit", "finetune_size": n})
            for cell, n in sizes.items()}
  assert report.median_ratio_curves(tuned, series) == {"maxvit n=16": [(8, 0.6, 1)],
                                                       "maxvit n=4": [(2, 0.8, 2)]}


def test_simulated_report_says_so():
  text = report.report_markdown(_table1_records() + _table2_records(), name="smoke", group="scratch",
                                variants=["maxvit"], reports=["table1", "table2"],
                                simulated=True)
  assert text.startswith("# Sweep `smoke`\n\n> **Simulated data.**")
  assert "### Table I" in text and "### Table II" in text


def test_maxvit2_ref_is_shown_beside_the_papers_maxvit2_numbers():
  text = report.table1_markdown([], "scratch", ["maxvit2_ref"])
  assert "| VOT-MaxViT-2 (reference merge) | 421/-- | 542/18 |" in text
  text = report.table2_markdown([], "scratch", ["maxvit2_ref"])
  assert "| VOT-MaxViT-2 (reference merge) | 1308 | 783 |" in text


def test_importing_report_loads_no_training_stack():
  import subprocess
  import sys

  code = ("import sys, vot_jax.report; "
          "print(sorted({m.split('.')[0] for m in sys.modules} & {'jax', 'optax', 'orbax', 'flax'}))")
  out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
  assert out.returncode == 0, out.stderr
  assert out.stdout.strip() == "[]"


# --------------------------------------------------------------------------
# Any valid spec, any subset of its results: the report renders.

_POOL = ("ball_single", "ball_double", "ball_quintuple", "foam_single", "cube_single",
         "icosahedron_single", "icosahedron_quintuple", "icosahedron_quintuple_static",
         "ball_green_single")


@st.composite
def _raw_specs(draw):
  """Spec documents as a user might write them: one or two groups from scratch, maybe
  fine-tuning groups from them, evaluations of any group by `self` and/or `pairs`."""
  subsets = st.lists(st.sampled_from(_POOL), min_size=1, max_size=4, unique=True)
  train = [{"name": "scratch", "subsets": draw(subsets)}]
  if draw(st.booleans()):
    train.append({"name": "other", "subsets": draw(subsets)})
  for i in range(draw(st.integers(0, 2))):
    source = draw(st.sampled_from(train))  # a fine-tuning group too: the validator decides
    sources = draw(st.lists(st.sampled_from(list(source["subsets"])), min_size=1, unique=True))
    targets = draw(st.lists(st.sampled_from(_POOL), min_size=len(sources),
                            max_size=len(sources)))
    train.append({"name": f"tune{i}", "from": source["name"],
                  "subsets": dict(zip(sources, targets, strict=True)),
                  "sizes": {"default": draw(st.lists(st.integers(1, 9), min_size=1,
                                                     max_size=3))}})
  evals = []
  for group in train:
    trained_on = list(group["subsets"].values() if "from" in group else group["subsets"])
    pairs = draw(st.lists(st.tuples(st.sampled_from(trained_on), st.sampled_from(_POOL)),
                          max_size=3, unique=True))
    self_eval = draw(st.booleans())
    if self_eval or pairs:
      evals.append({"train": group["name"], "self": self_eval, "pairs": [list(p) for p in pairs]})
  return {
      "name": "h", "data": {"data_dir": "d", "simulate": {"subsets": "all", "train": 2, "test": 1}},
      "models": {"preset": "tiny", "variants": draw(st.lists(
          st.sampled_from(("maxvit", "maxvit2", "maxvit2_ref", "swin")), min_size=1,
          max_size=2, unique=True))},
      "experiments": {"train": train, "eval": evals or [{"train": "scratch", "self": True}]},
      "reports": draw(st.lists(st.sampled_from(spec_lib.REPORTS), unique=True)),
  }


def _record_of(p, e, pe: float) -> dict:
  """The fields of a sweep's record (sweep.run_eval_cells) that the report reads."""
  cell = next(c for c in p.train if c.id == e.train)
  return {"variant": cell.variant, "train": cell.train_label, "train_subset": cell.subset,
          "train_group": cell.group, "finetune_size": cell.max_train_examples,
          "source_subset": cell.source_subset, "test": e.test, "pe": pe,
          "pe_zeros": 3200.0, "pe_train_mean": 2900.0, "skill": 1 - pe / 2900.0,
          "train_cell": cell.id, "eval_id": e.id, "image_size": 64,
          "predictions": f"cells/{cell.id}/eval/{e.test}.npz"}


# The crash: a fine-tune group evaluated by pairs only, its source evaluated on the
# fine-tuning subset (report.finetune_curves raised KeyError).
_PAIRS_ONLY = {
    "name": "h", "data": {"data_dir": "d", "simulate": {"subsets": "all", "train": 2, "test": 1}},
    "models": {"preset": "tiny", "variants": ["maxvit"]},
    "experiments": {
        "train": [{"name": "scratch", "subsets": ["ball_single"]},
                  {"name": "tune", "from": "scratch", "subsets": {"ball_single": "ball_double"},
                   "sizes": {"default": [4]}}],
        "eval": [{"train": "scratch", "pairs": [["ball_single", "ball_double"]]},
                 {"train": "tune", "pairs": [["ball_double", "ball_single"]]}]},
    "reports": ["fig5"],
}


@settings(max_examples=15, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@example(raw=_PAIRS_ONLY, keep=[True])
@given(raw=_raw_specs(), keep=st.lists(st.booleans(), min_size=1, max_size=32))
def test_any_valid_spec_and_any_part_of_its_results_render(raw, keep, tmp_path_factory):
  """`keep` picks the finished evaluations: eval i when keep[i % len(keep)]."""
  from vot_jax import sweep

  try:
    s = spec_lib.parse_spec(raw)
  except spec_lib.SpecError:
    assume(False)
  p = spec_lib.plan(s)
  records = [_record_of(p, e, 37.0 * (i + 1)) for i, e in enumerate(p.evals)
             if keep[i % len(keep)]]
  workdir = tmp_path_factory.mktemp("report")
  layout = sweep.Layout(workdir, workdir / "raw", workdir / "tfds")
  text = sweep.write_report(s, layout, records).read_text()
  assert text.startswith(f"# Sweep `{s.name}`") and f"{len(records)} evaluations" in text
  for name, title in (("table1", "### Table I:"), ("table2", "### Table II:"),
                      ("fig5", "### Fig. 5:")):
    assert (title in text) == (name in s.reports)
  assert "## Findings" in text and "| (v) |" in text


# --------------------------------------------------------------------------
# Findings: each of the paper's claims, holding and not, on hand-made records.


def _finding(records, key, variants=("maxvit",)):
  return next(f for f in report.findings(records, "scratch", list(variants)) if f.key == key)


def _skilled(record, skill):
  return {**record, "skill": skill}


def test_the_papers_own_tables_recount_to_its_numbers_or_say_where_not():
  paper_pe = report._PAPER_SELF_PE
  assert report.background_rises(paper_pe, list(report.PAPER_TABLE1))[:2] == (21, 24)
  # The text says 12 of 17; Table I's PEs give 10 strictly lower, and Cube Quintuple ties.
  assert report.maxvit_wins(paper_pe, "maxvit", "maxvit2")[:3] == (10, 1, 17)
  assert report.largest_gap_group(report.PAPER_TABLE2)[0] == 3
  # Table II's Background columns: dynamic->static 186/38/164, static->dynamic 13/21/73.
  below, compared, dynamic, static = report.dynamic_generalises(report.PAPER_TABLE2)
  assert (below, compared, round(dynamic), round(static)) == (0, 3, 129, 36)


def _background_records(double, triple):
  records = []
  for obj in ("ball", "cube"):
    records += [_record("maxvit", f"{obj}_single", f"{obj}_single", 100.0),
                _record("maxvit", f"{obj}_double", f"{obj}_double", double),
                _record("maxvit", f"{obj}_triple", f"{obj}_triple", triple)]
  return records


def test_finding_i_more_background_objects_raise_pe():
  f = _finding(_background_records(150.0, 120.0), "i")
  assert (f.verdict, f.ours, f.paper) == ("yes", "4/4 cells (4 of 8 not in this sweep)",
                                          "21/24 cells")
  f = _finding(_background_records(150.0, 90.0), "i")  # 2 of 4 is not "most cases"
  assert (f.verdict, f.ours) == ("no", "2/4 cells (4 of 8 not in this sweep)")
  f = _finding(_background_records(150.0, 120.0)[:1], "i")
  assert (f.verdict, f.ours) == ("cannot tell", "--") and "Single" in f.why


def _pair_records(cross, variant="maxvit", self_pe=10.0):
  """Table II records whose GP on every column is `cross[group] - self_pe`."""
  records = []
  for group, _, _, x, y in report.TABLE2_PAIRS:
    records += [_record(variant, x, y, cross[group]), _record(variant, y, x, cross[group]),
                _record(variant, x, x, self_pe), _record(variant, y, y, self_pe)]
  return records


def test_finding_ii_colour_gives_the_largest_gap():
  cross = {"Friction": 300.0, "Shape": 200.0, "Color": 510.0, "Background": 100.0}
  f = _finding(_pair_records(cross), "ii")
  assert f.verdict == "yes"
  assert f.ours == "Color largest in 1/1 variants (mean GP: Color 500, next Friction 290)"
  assert f.paper == "Color largest in 3/3 variants (mean GP: Color 1432, next Friction 831)"
  f = _finding(_pair_records({**cross, "Shape": 610.0}), "ii")
  assert (f.verdict, f.ours) == ("no", "Color largest in 0/1 variants (mean GP: Color 500, "
                                       "next Shape 600)")
  f = _finding(_pair_records(cross)[4:], "ii")  # no Friction pair
  assert f.verdict == "cannot tell" and "missing: Friction: Foam, Friction: Ball)" in f.why


def _background_pair(dynamic_on_static, static_on_dynamic, variant="maxvit"):
  dyn, static = "icosahedron_quintuple", "icosahedron_quintuple_static"
  return [_record(variant, dyn, dyn, 20.0), _record(variant, static, static, 30.0),
          _record(variant, dyn, static, dynamic_on_static),
          _record(variant, static, dyn, static_on_dynamic)]


def test_finding_iii_dynamic_backgrounds_generalise_better():
  f = _finding(_background_pair(50.0, 120.0), "iii")  # GP 20 vs 100
  assert (f.verdict, f.ours) == ("yes", "1/1 variants (mean GP dynamic->static 20, "
                                        "static->dynamic 100)")
  assert "0/3 variants" in f.paper and "the table says the reverse of the text" in f.paper_note
  f = _finding(_background_pair(230.0, 120.0), "iii")
  assert f.verdict == "no" and f.ours.startswith("0/1 variants")
  records = _background_pair(230.0, 120.0) + _background_pair(40.0, 120.0, "swin")
  assert _finding(records, "iii", ("maxvit", "swin")).ours.startswith("1/2 variants")
  assert _finding(_background_pair(50.0, 120.0)[:3], "iii").verdict == "cannot tell"


def _variant_pair(maxvit, other, variant="maxvit2"):
  subsets = report.TABLE1_COLUMNS[:len(maxvit)]
  return ([_record("maxvit", s, s, pe) for s, pe in zip(subsets, maxvit, strict=True)]
          + [_record(variant, s, s, pe) for s, pe in zip(subsets, other, strict=True)])


def test_finding_iv_maxvit_beats_maxvit2():
  both = ("maxvit", "maxvit2")
  f = _finding(_variant_pair([1.0, 2.0, 3.0, 4.0], [2.0, 3.0, 3.0, 1.0]), "iv", both)
  assert (f.verdict, f.ours) == ("no", "2/4 cells (1 tie)")  # half is not "generally"
  assert f.paper == "12/17 cells (its Table I's PEs: 10/17, 1 tie)"
  f = _finding(_variant_pair([1.0, 2.0, 3.0], [2.0, 3.0, 1.0]), "iv", both)
  assert (f.verdict, f.ours) == ("yes", "2/3 cells (0 ties)")
  records = _variant_pair([1.0, 2.0, 3.0], [2.0, 3.0, 1.0], "maxvit2_ref")
  f = _finding(records, "iv", ("maxvit", "maxvit2_ref"))
  assert f.ours == "2/3 cells (0 ties; against VOT-MaxViT-2 (reference merge))"
  f = _finding(records, "iv", ("maxvit",))
  assert (f.verdict, f.ours) == ("cannot tell", "--") and "needs VOT-MaxViT and" in f.why


def _finetune_records(pretrained, tuned):
  records = [_record("maxvit", "ball_single", "ball_quintuple", pretrained)]
  for size, pe in tuned.items():
    records.append(_record("maxvit", "ball_quintuple", "ball_quintuple", pe, "finetune", size,
                           "ball_single"))
  return records


def test_finding_v_small_finetuning_sets_can_hurt():
  f = _finding(_finetune_records(900.0, {4: 950.0, 8: 1000.0, 16: 700.0}), "v")
  assert (f.verdict, f.ours) == ("yes", "1/1 curves; PE rises with the set size somewhere in 1/1")
  f = _finding(_finetune_records(900.0, {4: 850.0, 8: 700.0}), "v")
  assert (f.verdict, f.ours) == ("no", "0/1 curves; PE rises with the set size somewhere in 0/1")
  f = _finding(_finetune_records(900.0, {}), "v")
  assert (f.verdict, f.ours) == ("cannot tell", "--") and "size 0" in f.why


def test_findings_section_says_what_fails_and_which_models_did_not_learn():
  records = [_skilled(r, -0.1) for r in _background_records(150.0, 90.0)]
  records += [_skilled(r, 0.5) for r in _finetune_records(900.0, {4: 950.0})]
  records[-1]["skill"] = -0.2  # the fine-tuned model does not beat its constant
  text = report.findings_markdown(records, "scratch", ["maxvit"])
  assert text.startswith("## Findings\n")
  assert "| (i) | **more background objects raise PE**" in text
  assert "| 21/24 cells | 2/4 cells (4 of 8 not in this sweep) | no | no: none of 6 beats" in text
  assert "Finding (i), more background objects raise PE, does **not** hold" in text
  assert "Row (i) compares models that did not learn: 6 of its 6 evaluations" in text
  assert "| yes | partly: 1 of 2 do not beat their constant |" in text
  assert "In row (v), 1 of 2 evaluations do not beat their train-mean constant" in text
  assert "Finding (ii) cannot be evaluated from these records: no variant has all" in text
  assert report.SIMULATOR_CAVEAT in text
  assert "its own Table I give 10 of 17 (1 tie)" in text
  assert report.SIMULATOR_CAVEAT not in report.findings_markdown(records, "scratch", ["maxvit"],
                                                                 simulated=False)
  full = report.report_markdown(records, name="s", group="scratch", variants=["maxvit"],
                                reports=[], simulated=True)
  assert "## Findings" in full

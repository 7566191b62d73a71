"""Tables I and II and Fig. 4/5-style plots from a sweep's evaluation records.

Everything here is a function of the records (the lines of results.jsonl) and,
for the Fig. 4 panels, of arrays handed in: no devices, no datasets. The GP
rule lives in `vot_jax.scores.generalisation_gap`, used for every cell.
"""

from __future__ import annotations

import dataclasses
import itertools
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from matplotlib.figure import Figure  # the object API: no pyplot state, no window
from matplotlib.patches import Rectangle

from vot_jax.config import GRID
from vot_jax.scores import generalisation_gap

VARIANT_TITLES = {"maxvit": "VOT-MaxViT", "maxvit2": "VOT-MaxViT-2",
                  "maxvit2_ref": "VOT-MaxViT-2 (reference merge)", "swin": "VOT-Swin-T"}
TABLE1_OBJECTS = ("ball", "cube", "foam", "icosahedron")
TABLE1_BACKGROUNDS = ("single", "double", "triple", "quintuple")
TABLE1_SHORT = {"single": "Sig.", "double": "Dou.", "triple": "Tri.", "quintuple": "Quin.",
                "quintuple_static": "Quin_S"}
# Table II: (group, column X, column Y, subset X, subset Y). Column X is the
# model trained on X tested on Y, minus the model trained on Y tested on Y.
TABLE2_PAIRS = (
    ("Friction", "Foam", "Ball", "foam_single", "ball_single"),
    ("Shape", "Cube", "Icosahedron", "cube_single", "icosahedron_single"),
    ("Color", "Ball_R", "Ball_G", "ball_single", "ball_green_single"),
    ("Background", "Dynamic", "Static", "icosahedron_quintuple", "icosahedron_quintuple_static"),
)

TABLE1_COLUMNS = (*(f"{o}_{b}" for o in TABLE1_OBJECTS for b in TABLE1_BACKGROUNDS),
                  "icosahedron_quintuple_static")

# The paper's own numbers (real data, paper preset), for comparison only.
_PAPER_TABLE1_ROWS = {  # variant -> (PE, GP) in TABLE1_COLUMNS order; GP None on Single
    "maxvit": ((413, None), (512, 134), (481, 132), (218, 858), (15, None), (65, 191),
               (33, 730), (28, 639), (62, None), (164, 465), (129, 443), (55, 232),
               (33, None), (42, 225), (25, 368), (23, 591), (30, 104)),
    "maxvit2": ((421, None), (542, 18), (455, 1042), (160, 1404), (20, None), (62, 659),
                (36, 601), (28, 538), (63, None), (174, 345), (127, 303), (56, 180),
                (34, None), (46, 127), (24, 224), (24, 272), (27, 367)),
    "swin": ((508, None), (592, 414), (685, 887), (300, 1214), (23, None), (80, 183),
             (40, 806), (36, 785), (97, None), (209, 467), (151, 455), (73, 368),
             (55, None), (58, 310), (30, 458), (28, 465), (33, 521)),
}
PAPER_TABLE1 = {v: dict(zip(TABLE1_COLUMNS, row, strict=True))
                for v, row in _PAPER_TABLE1_ROWS.items()}
PAPER_TABLE2 = {  # variant -> the eight columns, in TABLE2_PAIRS order (X, Y per group)
    "maxvit": (1033, 203, 654, 612, 1098, 1509, 186, 13),
    "maxvit2": (1308, 783, 769, 780, 1372, 1538, 38, 21),
    "swin": (554, 1103, 869, 973, 1485, 1590, 164, 73),
}
# The paper's MaxViT-2 numbers come from the reference's model, with its grid merge: the
# variant that reruns them as they were computed is maxvit2_ref, so it is shown beside them.
PAPER_ROW = {"maxvit2_ref": "maxvit2"}


def _paper(table: Mapping[str, Any], variants: Sequence[str]) -> dict[str, Any]:
  """The paper's rows of `table` for the sweep's `variants`."""
  return {v: table[PAPER_ROW.get(v, v)] for v in variants if PAPER_ROW.get(v, v) in table}


def pe_lookup(records: Iterable[Mapping], group: str) -> dict[tuple[str, str, str], float]:
  """(variant, train subset, test subset) -> PE for the train group `group`."""
  return {(r["variant"], r["train_subset"], r["test"]): float(r["pe"])
          for r in records if r["train_group"] == group}


def _single_of(subset: str) -> str:
  return subset.split("_", 1)[0] + "_single"


def cross_pairs(report: str, finetunes: Mapping[str, str]) -> tuple[tuple[str, str], ...]:
  """The (train subset, test subset) zero-shot evaluations `report` reads
  besides each model's own test split: a spec's `pairs_for`. `finetunes` maps
  each subset the models are fine-tuned from to the subset they are tuned on."""
  if report == "table1":  # each Single model on its object's other backgrounds
    return tuple((_single_of(s), s) for s in TABLE1_COLUMNS if _single_of(s) != s)
  if report == "table2":  # both directions of each pair
    return tuple(p for *_, x, y in TABLE2_PAIRS for p in ((x, y), (y, x)))
  return tuple(finetunes.items())  # fig5: each curve's size-0 point, the model before tuning


def table1_cells(pe: Mapping[tuple[str, str, str], float],
                 variants: Sequence[str]) -> dict[str, dict[str, tuple[float | None, float | None]]]:
  """variant -> subset -> (PE of the model trained on it, GP of the Single
  model on it); None where the sweep has no such evaluation."""
  cells = {}
  for variant in variants:
    row = {}
    for subset in TABLE1_COLUMNS:
      own = pe.get((variant, subset, subset))
      single = _single_of(subset)
      cross = pe.get((variant, single, subset)) if subset != single else None
      gp = generalisation_gap(cross, own) if cross is not None and own is not None else None
      row[subset] = (own, gp)
    cells[variant] = row
  return cells


def table2_cells(pe: Mapping[tuple[str, str, str], float],
                 variants: Sequence[str]) -> dict[str, list[float | None]]:
  """variant -> the eight Table II GPs; an 'Average' row over the variants
  that have every column."""
  rows: dict[str, list[float | None]] = {}
  for variant in variants:
    row: list[float | None] = []
    for _, _, _, x, y in TABLE2_PAIRS:
      for trained, tested in ((x, y), (y, x)):
        cross, own = pe.get((variant, trained, tested)), pe.get((variant, tested, tested))
        row.append(generalisation_gap(cross, own) if None not in (cross, own) else None)
    rows[variant] = row
  complete = [r for r in rows.values() if None not in r]
  if complete:
    rows["Average"] = list(np.mean(np.array(complete, dtype=float), axis=0))
  return rows


def _fmt(value: float | None) -> str:
  return "--" if value is None else f"{value:.0f}"


def _fmt_skill(value: float | None) -> str:
  return "--" if value is None else f"{value:.2f}"


def skill_lookup(records: Iterable[Mapping], group: str) -> dict[tuple[str, str, str], float]:
  """(variant, train subset, test subset) -> skill (1 - PE / PE of the train-mean constant)."""
  return {(r["variant"], r["train_subset"], r["test"]): float(r["skill"])
          for r in records if r["train_group"] == group and r.get("skill") is not None}


def table1_skill_cells(skill: Mapping[tuple[str, str, str], float],
                       variants: Sequence[str]) -> dict[str, dict[str, tuple]]:
  """variant -> subset -> (skill of the model trained on it, skill of the Single model on
  it): the two evaluations behind Table I's PE and GP."""
  return {v: {s: (skill.get((v, s, s)),
                  skill.get((v, _single_of(s), s)) if s != _single_of(s) else None)
              for s in TABLE1_COLUMNS} for v in variants}


def _markdown_table(header: Sequence[str], rows: Iterable[Sequence[str]]) -> str:
  lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
  lines += ["| " + " | ".join(row) + " |" for row in rows]
  return "\n".join(lines)


def _table1_markdown(cells: Mapping[str, Mapping[str, tuple]], fmt=_fmt) -> str:
  header = ["", *(f"{s.split('_', 1)[0].title()} {TABLE1_SHORT[s.split('_', 1)[1]]}"
                  for s in TABLE1_COLUMNS)]
  rows = [[VARIANT_TITLES.get(v, v), *(f"{fmt(a)}/{fmt(b)}" for a, b in row.values())]
          for v, row in cells.items()]
  return _markdown_table(header, rows)


def _table2_markdown(rows: Mapping[str, Sequence[float | None]]) -> str:
  header = [""]
  for group, x, y, _, _ in TABLE2_PAIRS:
    header += [f"{group}: {x}", f"{group}: {y}"]
  return _markdown_table(header, ([VARIANT_TITLES.get(v, v), *map(_fmt, row)]
                                  for v, row in rows.items()))


def table1_markdown(records: Sequence[Mapping], group: str, variants: Sequence[str]) -> str:
  """Table I (PE/GP) for the sweep, then the paper's, clearly labelled."""
  ours = _table1_markdown(table1_cells(pe_lookup(records, group), variants))
  skill = _table1_markdown(table1_skill_cells(skill_lookup(records, group), variants),
                           _fmt_skill)
  paper = _table1_markdown({v: {s: row[s] for s in TABLE1_COLUMNS}
                            for v, row in _paper(PAPER_TABLE1, variants).items()})
  return (f"### Table I: PE/GP, trained from scratch (group `{group}`)\n\n"
          "PE of the model trained on each subset, on its own test split / GP of the model "
          "trained on Single (of the same object) on that subset. `--`: not in this sweep.\n\n"
          f"**This sweep**\n\n{ours}\n\n"
          "**Skill of the same two evaluations** (1 - PE / PE of predicting the model's "
          "training mean grid on the same videos: 0 is no better than that constant, 1 is "
          f"perfect)\n\n{skill}\n\n"
          f"**The paper (real data, paper preset, Table I), for comparison**\n\n{paper}\n")


def table2_markdown(records: Sequence[Mapping], group: str, variants: Sequence[str]) -> str:
  """Table II (GP per controlled pair), then the paper's, clearly labelled."""
  ours = _table2_markdown(table2_cells(pe_lookup(records, group), variants))
  paper_rows: dict[str, Sequence[float | None]] = _paper(PAPER_TABLE2, variants)
  paper_rows["Average"] = list(np.mean([PAPER_TABLE2[v] for v in PAPER_TABLE2], axis=0))
  return (f"### Table II: zero-shot GP per controlled pair (group `{group}`)\n\n"
          "Column X of a pair: PE of the model trained on X tested on Y, minus PE of the model "
          "trained on Y tested on Y.\n\n"
          f"**This sweep**\n\n{ours}\n\n"
          "**The paper (real data, paper preset, Table II; Average over its three variants), "
          f"for comparison**\n\n{_table2_markdown(paper_rows)}\n")


def _finetune_records(records: Sequence[Mapping]) -> dict[str, dict[str, dict[int, Mapping]]]:
  """variant -> fine-tune subset -> {set size: its evaluation on that subset}; size 0 is the
  pre-trained model's evaluation there, where it was made."""
  points: dict[str, dict[str, dict[int, Mapping]]] = {}
  tuned = [r for r in records if r.get("finetune_size") is not None]
  for r in tuned:
    if r["test"] == r["train_subset"]:
      points.setdefault(r["variant"], {}).setdefault(r["test"], {})[r["finetune_size"]] = r
  sources = {(r["variant"], r["source_subset"], r["train_subset"]) for r in tuned}
  for r in records:
    key = (r["variant"], r["train_subset"], r["test"])
    if r.get("finetune_size") is None and key in sources:
      # setdefault: the fine-tuned cells themselves may be unevaluated on it (yet).
      points.setdefault(r["variant"], {}).setdefault(r["test"], {})[0] = r
  return points


def finetune_curves(records: Sequence[Mapping]) -> dict[str, dict[str, list[tuple[int, float]]]]:
  """variant -> fine-tune subset -> [(set size, PE)] sorted by size; the
  pre-trained model on the same subset (size 0) where it was evaluated."""
  return {v: {s: sorted((n, r["pe"]) for n, r in points.items()) for s, points in subsets.items()}
          for v, subsets in _finetune_records(records).items()}


def fig5_markdown(records: Sequence[Mapping]) -> str:
  rows = []
  for variant, subsets in _finetune_records(records).items():
    for subset, points in subsets.items():
      rows.append([VARIANT_TITLES.get(variant, variant), subset,
                   ", ".join(f"{n}: {r['pe']:.0f} ({_fmt_skill(r.get('skill'))})"
                             for n, r in sorted(points.items()))])
  table = _markdown_table(["variant", "fine-tuned on",
                           "set size: PE (skill); 0 = pre-trained only"], rows)
  return f"### Fig. 5: PE vs fine-tuning set size\n\n{table}\n\n![Fig. 5](plots/fig5_finetune.png)\n"


def plot_fig5(records: Sequence[Mapping], path: Path) -> Path | None:
  """PE vs fine-tuning set size, one panel per variant, one line per subset."""
  curves = finetune_curves(records)
  if not curves:
    return None
  fig = Figure(figsize=(5 * len(curves), 4))
  axes = fig.subplots(1, len(curves), squeeze=False)
  for ax, (variant, subsets) in zip(axes[0], curves.items(), strict=True):
    for subset, points in sorted(subsets.items()):
      sizes, pes = zip(*points, strict=True)
      ax.plot(sizes, pes, marker="o", label=subset)
    ax.set(title=VARIANT_TITLES.get(variant, variant), xlabel="fine-tuning videos (0: none)",
           ylabel="PE (255 scale)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
  fig.tight_layout()
  path.parent.mkdir(parents=True, exist_ok=True)
  fig.savefig(path, dpi=110)
  return path


def plot_gp_heatmap(records: Sequence[Mapping], group: str, variants: Sequence[str],
                    path: Path) -> Path | None:
  """GP of every zero-shot evaluation: rows = trained on, columns = tested on."""
  pe = pe_lookup(records, group)
  cross = sorted({(t, s) for (_, t, s) in pe if t != s})
  if not cross:
    return None
  trained = sorted({t for t, _ in cross})
  tested = sorted({s for _, s in cross})
  fig = Figure(figsize=(1 + 0.6 * len(tested) * len(variants), 1.5 + 0.45 * len(trained)))
  axes = fig.subplots(1, len(variants), squeeze=False)
  for ax, variant in zip(axes[0], variants, strict=True):
    grid = np.full((len(trained), len(tested)), np.nan)
    for i, t in enumerate(trained):
      for j, s in enumerate(tested):
        a, b = pe.get((variant, t, s)), pe.get((variant, s, s))
        if a is not None and b is not None:
          grid[i, j] = generalisation_gap(a, b)
    image = ax.imshow(grid, cmap="RdBu_r", vmin=-np.nanmax(np.abs(grid), initial=1),
                      vmax=np.nanmax(np.abs(grid), initial=1))
    for (i, j), value in np.ndenumerate(grid):
      if np.isfinite(value):
        ax.text(j, i, f"{value:.0f}", ha="center", va="center", fontsize=7)
    ax.set_xticks(range(len(tested)), tested, rotation=60, ha="right", fontsize=7)
    ax.set_yticks(range(len(trained)), trained, fontsize=7)
    ax.set(title=f"GP, {VARIANT_TITLES.get(variant, variant)}", xlabel="tested on",
           ylabel="trained on")
    fig.colorbar(image, ax=ax, shrink=0.8)
  fig.tight_layout()
  path.parent.mkdir(parents=True, exist_ok=True)
  fig.savefig(path, dpi=110)
  return path


def plot_predictions(examples: Sequence[Mapping[str, np.ndarray]], path: Path,
                     title: str = "") -> Path:
  """Fig. 4-style panels: for each example, its bottom-camera frames blended,
  the ground-truth grid outlined in green and the predicted grid as a heat map.

  Each example holds `bottom_video` (T, H, W, 3) uint8 RGB, `label` and `pred`
  (12, 16), and `id`.
  """
  fig = Figure(figsize=(4 * len(examples), 3.4))
  axes = fig.subplots(1, len(examples), squeeze=False)
  for ax, example in zip(axes[0], examples, strict=True):
    frames = np.asarray(example["bottom_video"], dtype=np.float32)
    height, width = frames.shape[1:3]
    ax.imshow(frames.mean(axis=0).astype(np.uint8))  # the whole push in one picture
    extent = (0, width, height, 0)
    ax.imshow(np.clip(example["pred"], 0, 1), cmap="magma", alpha=0.45, extent=extent,
              vmin=0, vmax=1)
    rows, cols = np.nonzero(np.asarray(example["label"]) > 0.5)
    cell_h, cell_w = height / GRID[0], width / GRID[1]
    for r, c in zip(rows, cols, strict=True):
      ax.add_patch(Rectangle((c * cell_w, r * cell_h), cell_w, cell_h, fill=False,
                                 edgecolor="lime", linewidth=1))
    ax.set_title(Path(str(example["id"])).name if "id" in example else "", fontsize=8)
    ax.axis("off")
  if title:
    fig.suptitle(title + "  (green: ground truth, heat: prediction)", fontsize=9)
  fig.tight_layout()
  path.parent.mkdir(parents=True, exist_ok=True)
  fig.savefig(path, dpi=110)
  return path


def learning_markdown(records: Sequence[Mapping], group: str) -> str:
  """Did the models learn? Each PE against the constant that predicts the training mean
  grid, on the same videos: the self cells' ratios, and every evaluation that does not
  beat its constant named in words."""
  scored = [r for r in records if r.get("pe_train_mean")]
  own = [r["pe"] / r["pe_train_mean"] for r in scored
         if r["train_group"] == group and r["test"] == r["train_subset"]]
  lines = ["### Did the models learn?\n",
           "A PE means something only beside a constant: `PE / PE(train mean)` compares each "
           "model with predicting its own training split's mean grid on the same test videos "
           "(below 1: the model beats the constant).\n"]
  if own:
    lines.append(f"- Self cells of `{group}` (trained and tested on one subset): "
                 f"{len(own)}; median PE / PE(train mean) {np.median(own):.2f}, worst "
                 f"{max(own):.2f}, best {min(own):.2f}.")
  worse = [r for r in scored if r["pe"] >= r["pe_train_mean"]]
  if not scored:
    lines.append("- No evaluation has a baseline yet.")
  elif not worse:
    lines.append(f"- All {len(scored)} evaluations beat their train-mean constant.")
  else:
    lines.append(f"- {len(worse)} of {len(scored)} evaluations do **not** beat their train-mean "
                 "constant, so their PE says nothing about the model:")
    lines += [f"  - {VARIANT_TITLES.get(r['variant'], r['variant'])} trained on "
              f"`{r['train']}`, tested on `{r['test']}`: PE {r['pe']:.0f}, constant "
              f"{r['pe_train_mean']:.0f}" for r in worse]
  return "\n".join(lines) + "\n"


# Above this many cells a panel's per-cell legend hides the curves: cells are coloured by
# variant (and fine-tuning set size) instead, with each one's median drawn over them.
MAX_LABELLED_CURVES = 8


def curve_series(record: Mapping) -> str:
  """The summary line the curve of a record's train cell belongs to: its variant, and for
  a fine-tune its set size, so that lines join only runs of the same length."""
  size = record.get("finetune_size")
  return f"{record['variant']} n={size}" if size is not None else record["variant"]


def median_ratio_curves(cells: Mapping[str, Sequence[tuple[int, float, float]]],
                        series: Mapping[str, str]) -> dict[str, list[tuple[int, float, int]]]:
  """series -> [(step, median test PE / PE(train mean) over its cells evaluated at that
  step, how many)], for the cells (`cell id -> [(step, pe, pe_train_mean)]`) of a group;
  `series` maps each cell id to its series (`curve_series`)."""
  by_step: dict[str, dict[int, list[float]]] = {}
  for cell, points in cells.items():
    for step, pe, baseline in points:
      by_step.setdefault(series[cell], {}).setdefault(step, []).append(pe / baseline)
  return {v: [(step, float(np.median(r)), len(r)) for step, r in sorted(steps.items())]
          for v, steps in sorted(by_step.items())}


def plot_learning_curves(curves: Mapping[str, Mapping[str, Sequence[tuple[int, float, float]]]],
                         series: Mapping[str, str], path: Path) -> Path | None:
  """Test PE / PE(train-mean constant) against the training step, one panel per train
  group and one line per cell (`curves`: group -> cell -> [(step, pe, pe_train_mean)];
  `series`: cell -> `curve_series`); the constant is the line at 1."""
  curves = {g: {c: p for c, p in cells.items() if p} for g, cells in curves.items()}
  curves = {g: cells for g, cells in curves.items() if cells}
  if not curves:
    return None
  fig = Figure(figsize=(6 * len(curves), 4))
  axes = fig.subplots(1, len(curves), squeeze=False)
  for ax, (group, cells) in zip(axes[0], curves.items(), strict=True):
    medians = median_ratio_curves(cells, series)
    colours = {name: f"C{i}" for i, name in enumerate(medians)}
    labelled = len(cells) <= MAX_LABELLED_CURVES
    for cell, points in sorted(cells.items()):
      steps, pes, baselines = zip(*points, strict=True)
      style = ({"marker": ".", "linewidth": 1, "label": cell} if labelled else
               {"color": colours[series[cell]], "linewidth": 0.7, "alpha": 0.3})
      ax.plot(steps, np.divide(pes, baselines), **style)
    if not labelled:
      for name, points in medians.items():
        steps, ratios, counts = zip(*points, strict=True)
        ax.plot(steps, ratios, color=colours[name], marker="o", linewidth=2.5,
                label=f"{name}: median of {max(counts)} cells")
    ax.axhline(1.0, color="black", linestyle="--", linewidth=1.5,
               label="train-mean constant")
    ax.set(title=f"learning curves: {group}", xlabel="training step",
           ylabel="test PE / PE(train-mean constant)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=6, ncol=2)
  fig.tight_layout()
  path.parent.mkdir(parents=True, exist_ok=True)
  fig.savefig(path, dpi=110)
  return path


# --------------------------------------------------------------------------
# Findings: the paper's five claims, each counted on the sweep's records the way the
# paper counts it on its own tables.

# What the paper's text states (the recounts of its tables sit beside them).
PAPER_BACKGROUND_CELLS = (21, 24)  # Sec. V-B "Complexity": Double/Triple PE above Single, Table I
PAPER_MAXVIT_CELLS = (12, 17)  # Sec. V-B, last paragraph: MaxViT below MaxViT-2, Table I
_PAPER_SELF_PE = {(v, s, s): row[s][0] for v, row in PAPER_TABLE1.items() for s in TABLE1_COLUMNS}
_BACKGROUND_PAIR = 3  # TABLE2_PAIRS index of Dynamic/Static
SIMULATOR_CAVEAT = ("On simulated data the simulator decides much of each answer: object "
                    "physics, rendering and clutter are all `tfds_cloudgripper.simulate`'s, so "
                    "these rows test the simulator as much as the models.")


@dataclasses.dataclass(frozen=True)
class Finding:
  """One of the paper's findings beside the sweep's number in the same form."""

  key: str  # "i" .. "v", as the report numbers them
  title: str  # the finding in a few words
  claim: str  # how it is counted, and where the paper says it
  paper: str  # the paper's number
  ours: str  # the sweep's number; "--" when it cannot tell
  verdict: str  # "yes", "no" or "cannot tell"
  why: str = ""  # for "cannot tell": what is missing
  skills: tuple[float | None, ...] = ()  # skill of each evaluation behind `ours`
  paper_note: str = ""  # where the paper's own table disagrees with its text


def _majority(hits: int, compared: int) -> str:
  """The paper's "most cases": more than half of the cells compared."""
  return "cannot tell" if compared == 0 else "yes" if 2 * hits > compared else "no"


def background_rises(pe: Mapping[tuple[str, str, str], float],
                     variants: Sequence[str]) -> tuple[int, int, list[tuple[str, str, str]]]:
  """Table I cells (variant, object, Double or Triple) whose self PE is above the same
  variant's Single self PE of that object: (above, compared, the evaluations compared).
  Quintuple stays out, as in the paper's count (its PEs fall there, Sec. V-B)."""
  above, compared, used = 0, 0, set()
  for variant in variants:
    for obj in TABLE1_OBJECTS:
      single = (variant, f"{obj}_single", f"{obj}_single")
      for background in ("double", "triple"):
        cell = (variant, f"{obj}_{background}", f"{obj}_{background}")
        if single in pe and cell in pe:
          compared += 1
          above += pe[cell] > pe[single]
          used |= {single, cell}
  return above, compared, sorted(used)


def maxvit_wins(pe: Mapping[tuple[str, str, str], float], a: str,
                b: str) -> tuple[int, int, int, list[tuple[str, str, str]]]:
  """Table I subsets where variant `a`'s self PE is below `b`'s: (below, ties, compared,
  the evaluations compared)."""
  below = ties = compared = 0
  used = []
  for subset in TABLE1_COLUMNS:
    ka, kb = (a, subset, subset), (b, subset, subset)
    if ka in pe and kb in pe:
      compared += 1
      below += pe[ka] < pe[kb]
      ties += pe[ka] == pe[kb]
      used += [ka, kb]
  return below, ties, compared, used


def _group_means(row: Sequence[float]) -> dict[str, float]:
  """Table II group -> the mean of its two GPs."""
  return {g: (row[2 * i] + row[2 * i + 1]) / 2 for i, (g, *_) in enumerate(TABLE2_PAIRS)}


def largest_gap_group(rows: Mapping[str, Sequence[float | None]]) -> tuple[int, dict[str, float]]:
  """(variants whose largest Table II group mean is Color, the group means over the
  variants with all eight GPs); (0, {}) when none has all eight."""
  complete = [r for v, r in rows.items() if v != "Average" and None not in r]
  if not complete:
    return 0, {}
  colour = 0
  for row in complete:
    means = _group_means(row)
    colour += max(means, key=means.__getitem__) == "Color"
  return colour, _group_means(list(np.mean(np.array(complete, dtype=float), axis=0)))


def dynamic_generalises(
    rows: Mapping[str, Sequence[float | None]]) -> tuple[int, int, float, float]:
  """Variants whose GP trained-on-Dynamic-tested-on-Static is below the reverse one's:
  (below, compared, mean dynamic->static GP, mean static->dynamic GP)."""
  i = 2 * _BACKGROUND_PAIR
  pairs = [(r[i], r[i + 1]) for v, r in rows.items()
           if v != "Average" and r[i] is not None and r[i + 1] is not None]
  if not pairs:
    return 0, 0, float("nan"), float("nan")
  dynamic, static = np.mean(np.array(pairs, dtype=float), axis=0)
  return sum(d < s for d, s in pairs), len(pairs), float(dynamic), float(static)


def _table2_evaluations(variant: str, pair: tuple) -> list[tuple[str, str, str]]:
  _, _, _, x, y = pair
  return [(variant, x, y), (variant, y, y), (variant, y, x), (variant, x, x)]


def finetune_hurts(records: Sequence[Mapping]) -> tuple[int, int, int, int, list[float | None]]:
  """Fig. 5 curves (`finetune_curves`) whose smallest fine-tuning set gives a higher PE
  than the pre-trained model before fine-tuning: (higher, compared, curves where PE rises
  somewhere with the set size, curves with two or more sizes, the skills of the
  evaluations compared)."""
  higher = compared = rising = long = 0
  skills: list[float | None] = []
  for subsets in _finetune_records(records).values():
    for points in subsets.values():
      sizes = sorted(n for n in points if n > 0)
      start = points.get(0)
      if start is not None and sizes:
        compared += 1
        first = points[sizes[0]]
        higher += first["pe"] > start["pe"]
        skills += [start.get("skill"), first.get("skill")]
      if len(sizes) >= 2:
        long += 1
        rising += any(points[b]["pe"] > points[a]["pe"] for a, b in itertools.pairwise(sizes))
  return higher, compared, rising, long, skills


def _finding_background(pe, skill, variants) -> Finding:
  above, compared, used = background_rises(pe, variants)
  p_above, p_compared, _ = background_rises(_PAPER_SELF_PE, tuple(PAPER_TABLE1))
  paper = f"{PAPER_BACKGROUND_CELLS[0]}/{PAPER_BACKGROUND_CELLS[1]} cells"
  if (p_above, p_compared) != PAPER_BACKGROUND_CELLS:
    paper += f" (its Table I's PEs: {p_above}/{p_compared})"
  possible = len(variants) * len(TABLE1_OBJECTS) * 2
  ours = f"{above}/{compared} cells" if compared else "--"
  if 0 < compared < possible:
    ours += f" ({possible - compared} of {possible} not in this sweep)"
  return Finding(
      "i", "more background objects raise PE",
      "Double and Triple self PE above Single's, per variant and object (Table I; "
      "Sec. V-B, Complexity: \"higher ... for most cases (21 out of 24)\")",
      paper, ours, _majority(above, compared),
      "" if compared else "no object has its Single and its Double or Triple model each "
      "tested on its own subset", tuple(skill.get(k) for k in used))


def _finding_colour(pe, skill, variants) -> Finding:
  rows = table2_cells(pe, variants)
  colour, means = largest_gap_group(rows)
  p_colour, p_means = largest_gap_group(PAPER_TABLE2)

  def number(hits, means, n):
    top = sorted(means, key=means.__getitem__, reverse=True)
    nxt = next(g for g in top if g != "Color")
    return (f"Color largest in {hits}/{n} variants (mean GP: Color {means['Color']:.0f}, "
            f"next {nxt} {means[nxt]:.0f})")

  complete = [v for v in variants if None not in rows[v]]
  if not complete:
    columns = [f"{g}: {c}" for g, x, y, _, _ in TABLE2_PAIRS for c in (x, y)]
    missing = [c for i, c in enumerate(columns) if any(rows[v][i] is None for v in variants)]
    return Finding("ii", "a colour change gives the largest GP", _COLOUR_CLAIM,
                   number(p_colour, p_means, len(PAPER_TABLE2)), "--", "cannot tell",
                   "no variant has all eight Table II GPs (missing: " + ", ".join(missing) + ")")
  used = [k for v in complete for pair in TABLE2_PAIRS for k in _table2_evaluations(v, pair)]
  verdict = "yes" if max(means, key=means.__getitem__) == "Color" else "no"
  return Finding("ii", "a colour change gives the largest GP", _COLOUR_CLAIM,
                 number(p_colour, p_means, len(PAPER_TABLE2)),
                 number(colour, means, len(complete)), verdict,
                 skills=tuple(skill.get(k) for k in dict.fromkeys(used)))


_COLOUR_CLAIM = ("the Color pair (Ball_R/Ball_G) has the largest mean GP of the four Table II "
                 "groups (Table II; Sec. V-C, Color: \"the highest among the four controlled "
                 "experiments\")")


def _finding_dynamics(pe, skill, variants) -> Finding:
  rows = table2_cells(pe, variants)
  below, compared, dynamic, static = dynamic_generalises(rows)
  p_below, p_compared, p_dynamic, p_static = dynamic_generalises(PAPER_TABLE2)

  def number(below, compared, dynamic, static):
    return (f"{below}/{compared} variants (mean GP dynamic->static {dynamic:.0f}, "
            f"static->dynamic {static:.0f})")

  note = ""
  if _majority(p_below, p_compared) != "yes":
    note = ("The paper states finding (iii) in words (Sec. V-B, Dynamics; Sec. V-E (i)), but "
            "its own Table II, read by its own column rule (column X: trained on X, tested on "
            "its partner, minus the partner's scratch PE), has the dynamic->static GP below "
            f"the static->dynamic one in only {number(p_below, p_compared, p_dynamic, p_static)}"
            ": the table says the reverse of the text, or its Background columns are labelled "
            "the other way round.")
  used = [k for v in variants if rows[v][2 * _BACKGROUND_PAIR] is not None
          and rows[v][2 * _BACKGROUND_PAIR + 1] is not None
          for k in _table2_evaluations(v, TABLE2_PAIRS[_BACKGROUND_PAIR])]
  return Finding(
      "iii", "dynamic backgrounds generalise to static ones better than the reverse",
      "GP of the Icosahedron Quintuple (dynamic) model on Quintuple_Static below the GP of "
      "the Quintuple_Static model on Quintuple (Table II, Background; Sec. V-B, Dynamics)",
      f"stated in the text; its Table II: {number(p_below, p_compared, p_dynamic, p_static)}",
      number(below, compared, dynamic, static) if compared else "--",
      _majority(below, compared),
      "" if compared else "needs icosahedron_quintuple and icosahedron_quintuple_static each "
      "trained, tested on itself and on the other", tuple(skill.get(k) for k in used), note)


def _finding_maxvit(pe, skill, variants) -> Finding:
  p_below, p_ties, p_compared, _ = maxvit_wins(_PAPER_SELF_PE, "maxvit", "maxvit2")
  paper = f"{PAPER_MAXVIT_CELLS[0]}/{PAPER_MAXVIT_CELLS[1]} cells"
  note = ""
  if (p_below, p_compared) != PAPER_MAXVIT_CELLS:
    paper += f" (its Table I's PEs: {p_below}/{p_compared}, {p_ties} tie)"
    note = (f"The paper states {PAPER_MAXVIT_CELLS[0]} of {PAPER_MAXVIT_CELLS[1]} for finding "
            f"(iv) (Sec. V-B); the PEs of its own Table I give {p_below} of {p_compared} "
            f"({p_ties} tie), counting a cell where MaxViT's PE is strictly lower.")
  claim = ("VOT-MaxViT's self PE below VOT-MaxViT-2's, per Table I subset (Table I; Sec. V-B: "
           "\"outperforms VOT-MaxViT-2 (12 out of 17 cases)\")")
  title = "MaxViT beats MaxViT-2"
  other = next((v for v in ("maxvit2", "maxvit2_ref") if v in variants), None)
  if "maxvit" not in variants or other is None:
    return Finding("iv", title, claim, paper, "--", "cannot tell",
                   "needs VOT-MaxViT and VOT-MaxViT-2 in one sweep; it has "
                   + ", ".join(VARIANT_TITLES.get(v, v) for v in variants), paper_note=note)
  below, ties, compared, used = maxvit_wins(pe, "maxvit", other)
  ours = "--"
  if compared:
    ours = f"{below}/{compared} cells ({ties} tie{'s' * (ties != 1)}"
    ours += f"; against {VARIANT_TITLES[other]})" if other != "maxvit2" else ")"
  return Finding("iv", title, claim, paper, ours, _majority(below, compared),
                 "" if compared else "no Table I subset has both variants trained and tested "
                 "on it", tuple(skill.get(k) for k in used), note)


def _finding_finetune(records) -> Finding:
  higher, compared, rising, long, skills = finetune_hurts(records)
  ours = "--"
  if compared:
    ours = f"{higher}/{compared} curves"
    if long:
      ours += f"; PE rises with the set size somewhere in {rising}/{long}"
  verdict = "cannot tell" if not compared else "yes" if higher else "no"
  return Finding(
      "v", "small fine-tuning sets can hurt",
      "PE after fine-tuning on the smallest set above the pre-trained model's PE before it, "
      "on the fine-tuning subset (Fig. 5; Sec. V-E (iii): \"fine-tuning may even have a "
      "negative effect on model performance if the dataset size is not large enough\"; Sec. "
      "V-D: PE may rise with the set size while it is small); holds if any curve shows it",
      "stated; no numbers published (Fig. 5 is a plot)", ours, verdict,
      "" if compared else "needs a fine-tuning group with its source model evaluated on the "
      "fine-tuning subset (Fig. 5's size 0) and a fine-tuned model evaluated on it",
      tuple(skills))


def findings(records: Sequence[Mapping], group: str, variants: Sequence[str]) -> list[Finding]:
  """The paper's five findings, each counted on the sweep's records: from-scratch group
  `group` for Tables I and II, every fine-tuning group for Fig. 5."""
  pe = pe_lookup(records, group)
  skill = skill_lookup(records, group)
  return [_finding_background(pe, skill, variants), _finding_colour(pe, skill, variants),
          _finding_dynamics(pe, skill, variants), _finding_maxvit(pe, skill, variants),
          _finding_finetune(records)]


def _learned(skills: Sequence[float | None]) -> tuple[int, int, int]:
  """(beat their constant, do not, no baseline): a NaN skill has no baseline."""
  good = sum(s is not None and s > 0 for s in skills)
  bad = sum(s is not None and s <= 0 for s in skills)
  return good, bad, len(skills) - good - bad


def _evidence(skills: Sequence[float | None]) -> str:
  if not skills:
    return "--"
  good, bad, unknown = _learned(skills)
  n = len(skills)
  if good == n:
    return f"yes: all {n} beat their constant"
  if good == 0 and bad:
    return f"no: none of {n} beats its constant"
  if unknown == n:
    return f"unknown: none of {n} has a baseline"
  parts = [f"{bad} of {n} do not beat their constant"] if bad else []
  parts += [f"{unknown} of {n} have no baseline"] if unknown else []
  return "partly: " + "; ".join(parts)


def findings_markdown(records: Sequence[Mapping], group: str, variants: Sequence[str],
                      simulated: bool = True) -> str:
  """## Findings: one row per paper finding (its number, the sweep's, whether it holds
  here), then in words every finding that does not hold, cannot be told, or rests on
  models that did not beat their constants."""
  rows = findings(records, group, variants)
  table = _markdown_table(
      ["", "finding (how it is counted; where the paper says it)", "paper", "this sweep",
       "holds here?", "models learned? (evaluations behind the number)"],
      ([f"({f.key})", f"**{f.title}**: {f.claim}", f.paper, f.ours, f.verdict,
        _evidence(f.skills)] for f in rows))
  notes = []
  for f in rows:
    if f.verdict == "no":
      notes.append(f"- Finding ({f.key}), {f.title}, does **not** hold in this sweep: "
                   f"{f.ours} (the paper: {f.paper}).")
    elif f.verdict == "cannot tell":
      notes.append(f"- Finding ({f.key}) cannot be evaluated from these records: {f.why}.")
    good, bad, _ = _learned(f.skills)
    if bad and not good:
      notes.append(f"- Row ({f.key}) compares models that did not learn: {bad} of its "
                   f"{len(f.skills)} evaluations do not beat their train-mean constant, so its "
                   "verdict is no evidence for or against the finding.")
    elif bad:
      notes.append(f"- In row ({f.key}), {bad} of {len(f.skills)} evaluations do not beat "
                   "their train-mean constant: the comparisons that use them are between models "
                   "that did not learn.")
  papers = [f"- {f.paper_note}" for f in rows if f.paper_note]
  parts = ["## Findings\n",
           "The paper's findings, each counted on this sweep's records the way the paper "
           f"counts it on its own tables (Table I/II cells from group `{group}`). A row is "
           "evidence only where its models beat their train-mean constant (skill > 0).\n",
           table + "\n"]
  if simulated:
    parts.append(SIMULATOR_CAVEAT + "\n")
  if notes:
    parts.append("\n".join(notes) + "\n")
  if papers:
    parts.append("**The paper's own numbers**\n\n" + "\n".join(papers) + "\n")
  return "\n".join(parts)


def report_markdown(records: Sequence[Mapping], *, name: str, group: str,
                    variants: Sequence[str], reports: Sequence[str], simulated: bool,
                    plots: Sequence[Path] = ()) -> str:
  """The whole report.md: a header saying what the data was, the requested
  tables, links to the plots."""
  parts = [f"# Sweep `{name}`\n"]
  if simulated:
    parts.append("> **Simulated data.** These numbers come from recordings made by "
                 "`tfds_cloudgripper.simulate`, not from CloudGripper-Push-1K; they test the "
                 "pipeline and do not reproduce the paper. A trend means something only where "
                 "the models beat their constants (next section).\n")
  parts.append(f"{len(records)} evaluations. PE is on the 255 scale "
               "(mean over the 12x16 cells of (255 R - 255 P)^2, over the test split).\n")
  parts.append(learning_markdown(records, group))
  if "table1" in reports:
    parts.append(table1_markdown(records, group, variants))
  if "table2" in reports:
    parts.append(table2_markdown(records, group, variants))
  if "fig5" in reports:
    parts.append(fig5_markdown(records))
  parts.append(findings_markdown(records, group, variants, simulated))
  if plots:
    parts.append("### Plots\n\n" + "\n".join(f"![{p.stem}](plots/{p.name})" for p in plots))
  return "\n".join(parts) + "\n"

"""Tables I and II and Fig. 4/5-style plots from a sweep's evaluation records.

Everything here is a function of the records (the lines of results.jsonl) and,
for the Fig. 4 panels, of arrays handed in: no devices, no datasets. The GP
rule lives in `vot_jax.scores.generalisation_gap`, used for every cell.
"""

from __future__ import annotations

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


def finetune_curves(records: Sequence[Mapping]) -> dict[str, dict[str, list[tuple[int, float]]]]:
  """variant -> fine-tune subset -> [(set size, PE)] sorted by size; the
  pre-trained model on the same subset (size 0) where it was evaluated."""
  curves: dict[str, dict[str, dict[int, float]]] = {}
  tuned = [r for r in records if r.get("finetune_size") is not None]
  for r in tuned:
    if r["test"] == r["train_subset"]:
      curves.setdefault(r["variant"], {}).setdefault(r["test"], {})[r["finetune_size"]] = r["pe"]
  sources = {(r["variant"], r["source_subset"], r["train_subset"]) for r in tuned}
  for r in records:
    key = (r["variant"], r["train_subset"], r["test"])
    if r.get("finetune_size") is None and key in sources:
      # setdefault: the fine-tuned cells themselves may be unevaluated on it (yet).
      curves.setdefault(r["variant"], {}).setdefault(r["test"], {})[0] = r["pe"]
  return {v: {s: sorted(points.items()) for s, points in subsets.items()}
          for v, subsets in curves.items()}


def fig5_markdown(records: Sequence[Mapping]) -> str:
  curves = finetune_curves(records)
  skill = {(r["variant"], r["test"], r.get("finetune_size") or 0): r.get("skill")
           for r in records if r["test"] == r["train_subset"] or r.get("finetune_size") is None}
  rows = []
  for variant, subsets in curves.items():
    for subset, points in subsets.items():
      rows.append([VARIANT_TITLES.get(variant, variant), subset,
                   ", ".join(f"{n}: {pe:.0f} ({_fmt_skill(skill.get((variant, subset, n)))})"
                             for n, pe in points)])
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


def plot_learning_curves(curves: Mapping[str, Mapping[str, Sequence[tuple[int, float, float]]]],
                         path: Path) -> Path | None:
  """Test PE / PE(train-mean constant) against the training step, one panel per train
  group and one line per cell (`curves`: group -> cell -> [(step, pe, pe_train_mean)]);
  the constant is the line at 1."""
  curves = {g: {c: p for c, p in cells.items() if p} for g, cells in curves.items()}
  curves = {g: cells for g, cells in curves.items() if cells}
  if not curves:
    return None
  fig = Figure(figsize=(6 * len(curves), 4))
  axes = fig.subplots(1, len(curves), squeeze=False)
  for ax, (group, cells) in zip(axes[0], curves.items(), strict=True):
    for cell, points in sorted(cells.items()):
      steps, pes, baselines = zip(*points, strict=True)
      ax.plot(steps, np.divide(pes, baselines), marker=".", linewidth=1, label=cell)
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
  if plots:
    parts.append("### Plots\n\n" + "\n".join(f"![{p.stem}](plots/{p.name})" for p in plots))
  return "\n".join(parts) + "\n"

"""``experiment=ceiling``: the policy's own engine asked directly, with no training, for the
direction of the zero-shot test commands (:mod:`compass_rl.evaluation.engine_ceiling`), set
beside what the policy flies on the same classes in the same run and beside the paper.

The flown column reads this run's ``generalization`` (concepts) and ``rose16`` (secondary
intercardinals, numeric bearings under the 16-point wrapper) results, so ``experiment=all``
(which flies those first) gives the three side by side; run alone, the column says the
classes were not flown in this run.
"""

from __future__ import annotations

import csv
from dataclasses import replace
from pathlib import Path

import numpy as np

from compass_rl.checkpoint import RUN_KEYS, load_checkpoint
from compass_rl.config import dataclass_from_mapping
from compass_rl.evaluation.engine_ceiling import SETS, engine_ceiling
from compass_rl.evaluation.evaluate import EvalContext, Section, markdown_table, write_csv
from compass_rl.evaluation.plots import plt, save_figure
from compass_rl.language.corpus import build_corpus
from compass_rl.language.engines import EngineConfig, make_engine
from compass_rl.precision import without_lm_gradients

#: The paper's COMPASS (Qwen3-1.7B) on the same classes: (median error [deg], in sector).
PAPER_FLOWN = {"concept": (5.7, None), "secondary": (7.7, 0.75), "numeric": (2.0, None)}
#: Where a test set's flights are in the run folder: (experiment, category column, its value
#: prefix, half the sector "in sector" means [deg]).
FLOWN_IN = {"concept": ("generalization", "category", "concept", 22.5),
            "secondary": ("rose16", "family", "secondary", 11.25),
            "numeric": ("rose16", "family", "numeric", None)}


def flown(out_dir: Path, name: str) -> dict | None:
    """This run's flights of test set ``name``: flights, median error, share in sector
    (None: its experiment was not run here)."""
    experiment, column, prefix, half = FLOWN_IN[name]
    path = out_dir / experiment / f"{experiment}.csv"
    if not path.is_file():
        return None
    with path.open() as f:
        errors = np.array([float(r["heading_error_deg"]) for r in csv.DictReader(f)
                           if r[column].startswith(prefix)])
    if not len(errors):
        return None
    return {"flights": len(errors), "median_error_deg": float(np.median(errors)),
            "in_sector": None if half is None else float((errors <= half).mean())}


def _flown_cell(result: dict | None, experiment: str) -> str:
    if result is None:
        return f"not flown in this run (`experiment={experiment}`)"
    sector = "" if result["in_sector"] is None else f", {result['in_sector']:.0%} in sector"
    return f"{result['median_error_deg']:.1f}°{sector} ({result['flights']} flights)"


def ceiling(ctx: EvalContext) -> Section:
    """The engine asked zero- and few-shot against the policy flown and the paper."""
    s = ctx.settings
    if s["shots"] < 1 or s["numeric"] < 1:
        raise ValueError("scale.ceiling.shots and scale.ceiling.numeric must be >= 1")
    out = ctx.folder("ceiling")
    cfg = load_checkpoint(ctx.require_checkpoint(), expect=RUN_KEYS)["config"]
    if cfg["stage"] == "oracle":
        return Section("ceiling", "The engine's own ceiling",
                       "Not measured: an oracle-stage checkpoint reads no language.")
    config = dataclass_from_mapping(EngineConfig, cfg["engine"])
    if config.kind == "pretrained":  # the weights the policy was trained on, never a download
        config = replace(config, local_files_only=True)
    with without_lm_gradients():  # engine.dtype=auto: int8 on a CPU without bf16 units
        engine = make_engine(config)
        rows = engine_ceiling(engine, build_corpus(0), shots=s["shots"], numeric=s["numeric"],
                              seed=ctx.seed)
    precision = engine.precision
    del engine
    results = {name: flown(ctx.out_dir, name) for name in SETS}
    write_csv(out / "ceiling.csv", rows)
    table, seen = [], set()
    for r in rows:
        first = r["set"] not in seen
        seen.add(r["set"])
        paper = PAPER_FLOWN[r["set"]]
        exact = f"{r['exact']:.0%}" + (f" (cardinal concepts {r['cardinal_exact']:.0%})"
                                       if "cardinal_exact" in r else "")
        table.append([r["set"], r["mode"], r["prompts"], exact, f"{r['median_error_deg']:.1f}°",
                      _flown_cell(results[r["set"]], FLOWN_IN[r["set"]][0]) if first else "",
                      (f"{paper[0]:.1f}°" + (f", {paper[1]:.0%} in sector" if paper[1] else ""))
                      if first else ""])
    _figure(rows, results, out / "ceiling.png")
    body = (f"{config.name} ({precision}), asked with no training for the direction of the "
            f"zero-shot test commands: one test prompt per concept phrasing (8-point rose), "
            f"one per secondary-intercardinal phrasing (16-point rose), {s['numeric']} Numeric "
            f"test bearings; zero-shot and {s['shots']}-shot (examples from training prompts "
            f"of the training classes). Exact: within half a rose sector. Beside it the policy "
            f"flown on the same classes in this run and the paper's COMPASS (Qwen3-1.7B).\n\n"
            + markdown_table(["test set", "asked", "prompts", "exact", "median error",
                              "the policy, flown", "paper (COMPASS)"], table)
            + "\n\n![ceiling](ceiling/ceiling.png)\n")
    return Section("ceiling", "The engine's own ceiling", body)


def _figure(rows: list[dict], results: dict, path: Path) -> None:
    """Per test set: the engine's median error per way of asking, the policy's, the paper's."""
    fig, ax = plt.subplots(figsize=(8, 4), constrained_layout=True)
    names = list(SETS)
    modes = list(dict.fromkeys(r["mode"] for r in rows))
    width = 0.8 / (len(modes) + 2)
    for k, mode in enumerate(modes):
        values = [next((r["median_error_deg"] for r in rows
                        if r["set"] == n and r["mode"] == mode), np.nan) for n in names]
        ax.bar(np.arange(len(names)) + k * width, values, width, label=f"engine, {mode}")
    policy = [results[n]["median_error_deg"] if results[n] else np.nan for n in names]
    ax.bar(np.arange(len(names)) + len(modes) * width, policy, width, label="the policy, flown")
    ax.bar(np.arange(len(names)) + (len(modes) + 1) * width, [PAPER_FLOWN[n][0] for n in names],
           width, label="paper (COMPASS, Qwen3-1.7B)")
    ax.axhline(90, color="0.5", lw=0.8, ls="--")
    ax.set_xticks(np.arange(len(names)) + 0.4 - width / 2, names)
    ax.set_ylabel("median heading error [deg]")
    ax.legend(fontsize=7)
    save_figure(fig, path)

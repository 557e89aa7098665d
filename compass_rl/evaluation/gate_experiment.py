"""``experiment=confidence``: how well the reading's confidence tells misread flights from good
ones, and what the gate (``min_confidence``, :mod:`compass_rl.modules.gate`) stops and keeps.

The run's test flights, the concept prompts and the secondary intercardinals under the
16-point wrapper (both zero-shot classes) are flown with the gate off; each flight's
confidence (its robots' mean at the first control step, what the gate decides on) is set
beside its settled heading error. A gate at threshold t holds every flight below t, so
one ungated flight per prompt gives the whole curve: the share of the misread flights
(more than :data:`~compass_rl.evaluation.evaluate.MISREAD_DEG` off) it stops, and the
share of the others it keeps.
"""

from __future__ import annotations

import matplotlib.pyplot as plt
import numpy as np

from compass_rl.checkpoint import RUN_KEYS, load_checkpoint
from compass_rl.config import command_for
from compass_rl.evaluation.engine_table import cardinal_pick
from compass_rl.evaluation.evaluate import (MISREAD_DEG, EvalContext, Section, fly_policy,
                                            held_out_flights, markdown_table, write_csv)
from compass_rl.evaluation.plots import save_figure
from compass_rl.language.corpus import build_corpus
from compass_rl.language.draws import balanced_pick
from compass_rl.modules.gate import MIN_CONFIDENCE

#: Thresholds the curve is drawn at.
THRESHOLDS = np.round(np.linspace(0.0, 1.0, 101), 2)


def gate_shares(confidence, bad, threshold: float) -> tuple[float | None, float | None]:
    """``(share of the bad flights stopped, share of the good flights kept)`` by a gate
    holding the flights whose ``confidence`` is below ``threshold`` (None: no such flight)."""
    confidence, bad = np.asarray(confidence, dtype=float), np.asarray(bad, dtype=bool)
    held = confidence < threshold
    stopped = float(held[bad].mean()) if bad.any() else None
    kept = float((~held[~bad]).mean()) if (~bad).any() else None
    return stopped, kept


def flight_sets(ctx: EvalContext) -> dict[str, tuple[list, int | None]]:
    """``{category: (prompts, rose)}``: the run's test flights (the first ``test_flights``),
    the concept prompts (``per_direction`` per cardinal heading) and the secondary
    intercardinals (16-point wrapper, ``secondary`` of them over its sectors)."""
    s = ctx.settings
    corpus = build_corpus(0)
    run = load_checkpoint(ctx.require_checkpoint(), expect=RUN_KEYS)["config"]
    test, _ = held_out_flights(run)
    secondary = balanced_pick(corpus.select(split="test", klass="secondary"), s["secondary"],
                              ctx.seed, sectors=16)  # as experiment=rose16 picks them
    return {"test flights": (test[:s["test_flights"]], None),
            "concepts (zero-shot)": (cardinal_pick(corpus.select(split="test", klass="vague"),
                                                   s["per_direction"], ctx.seed), None),
            "secondary intercardinals (zero-shot)": (secondary, 16)}


def confidence(ctx: EvalContext) -> Section:
    """The gate's curve over the test flights and the zero-shot classes."""
    s = ctx.settings
    out = ctx.folder("confidence")
    rows = []
    for category, (prompts, rose) in flight_sets(ctx).items():
        if not prompts:  # test_flights: 0
            continue
        commands = [command_for(p).commands[0] for p in prompts]  # one policy per category
        metrics = []
        for i in range(0, len(prompts), s["fleets"]):
            batch = [command_for(p) for p in prompts[i:i + s["fleets"]]]
            metrics += fly_policy(ctx, "compass", batch, n_agents=s["n_agents"],
                                  duration=s["duration"], settle=s["settle"],
                                  commands=commands, rose=rose)[1]
        if "confidence" not in metrics[0]:
            raise ValueError("experiment=confidence needs a checkpoint with an anchor reader "
                             "(model.reader.anchors > 0): this one reads no confidence")
        for p, m in zip(prompts, metrics):
            moving = p.speed > 0
            rows.append({"category": category, "prompt": p.text, "klass": p.klass,
                         "heading_error_deg": m["heading_error_deg"] if moving else None,
                         "misread": bool(moving and m["heading_error_deg"] > MISREAD_DEG),
                         "confidence": m["confidence"]})
    write_csv(out / "confidence.csv", rows)
    conf = np.array([r["confidence"] for r in rows])
    bad = np.array([r["misread"] for r in rows])
    curve = [(t, *gate_shares(conf, bad, t)) for t in THRESHOLDS]
    _figure(rows, curve, out / "confidence.png")
    table = []
    for category in dict.fromkeys(r["category"] for r in rows):
        m = np.array([r["category"] == category for r in rows])
        stopped, kept = gate_shares(conf[m], bad[m], MIN_CONFIDENCE)
        table.append([category, int(m.sum()), int(bad[m].sum()), _share(stopped), _share(kept)])
    stopped, kept = gate_shares(conf, bad, MIN_CONFIDENCE)
    table.append(["all", len(rows), int(bad.sum()), _share(stopped), _share(kept)])
    best = max((c for c in curve if c[2] is not None and c[2] >= 0.95), key=lambda c: c[1] or 0,
               default=None)
    body = (f"N = {s['n_agents']}, {s['duration']:g} s flights, settled over the last "
            f"{s['settle']:g} s, flown with the gate off; a flight is misread when it settles "
            f"more than {MISREAD_DEG:g}° off; its confidence is its robots' mean at the first "
            f"control step. The gate at its default, min_confidence = {MIN_CONFIDENCE:g}:\n\n"
            + markdown_table(["flights", "count", "misread", "misread stopped", "others kept"],
                             table)
            + ("" if best is None else
               f"\n\nKeeping at least 95 % of the others, the gate stops at most "
               f"{_share(best[1])} of the misread flights (min_confidence = {best[0]:g}).")
            + "\n\n![confidence gate](confidence/confidence.png)\n")
    return Section("confidence", "Confidence of the reading and the gate", body)


def _share(value: float | None) -> str:
    return "–" if value is None else f"{value:.0%}"


def _figure(rows: list[dict], curve: list[tuple], path) -> None:
    fig, (ax, ax_s) = plt.subplots(1, 2, figsize=(11, 4), constrained_layout=True)
    t = [c[0] for c in curve]
    ax.plot(t, [c[1] for c in curve], label="misread flights stopped")
    ax.plot(t, [c[2] for c in curve], label="other flights kept")
    ax.axvline(MIN_CONFIDENCE, color="0.5", ls="--", lw=1, label="default min_confidence")
    ax.set_xlabel("min_confidence")
    ax.set_ylabel("share of flights")
    ax.legend(loc="lower left")
    for category, marker in zip(dict.fromkeys(r["category"] for r in rows), "o^s"):
        pick = [r for r in rows if r["category"] == category and r["heading_error_deg"] is not None]
        ax_s.scatter([r["confidence"] for r in pick],
                     [max(r["heading_error_deg"], 0.01) for r in pick], s=14, marker=marker,
                     label=category)
    ax_s.axhline(MISREAD_DEG, color="0.5", lw=1)
    ax_s.axvline(MIN_CONFIDENCE, color="0.5", ls="--", lw=1)
    ax_s.set_yscale("log")
    ax_s.set_xlabel("confidence at the first control step")
    ax_s.set_ylabel("settled heading error [deg]")
    ax_s.legend(loc="upper left", fontsize=8)
    save_figure(fig, path)

"""The fleet experiments: scalability ("go east" at growing N, against the expert, the
ablations and the centralised LLM) and communication faults (delayed and lost MAST
messages). Registered in :data:`compass_rl.evaluation.experiments.EXPERIMENTS`."""

from __future__ import annotations

import numpy as np

from compass_rl.envs.builders import make_schedule
from compass_rl.evaluation.evaluate import (Comparison, EvalContext, Section, available_baselines,
                                   comparison_table, fly_policy, fmt_cell, markdown_table,
                                   median, reference_block, skipped_note, write_csv)
from compass_rl.evaluation.llm_controller import LLMUnavailable
from compass_rl.evaluation.metrics import Trajectory
from compass_rl.evaluation.plots import plt, save_figure
from compass_rl.evaluation.faults import FaultConfig, FaultyChannel
from compass_rl.modules import MASTPolicy


# ----------------------------------------------------------------------------- scalability
def scalability(ctx: EvalContext) -> Section:
    """"go east" at growing N: COMPASS against the expert, the ablations and the LLM."""
    s = ctx.settings
    out = ctx.folder("scalability")
    baselines, skipped = available_baselines(ctx)
    policies = ["compass", "expert", *baselines]
    if ctx.llm_config is not None:
        policies.append("centralized_llm")
    else:
        skipped.append("centralized_llm (no llm.model configured)")
    schedule = make_schedule(command="go east")
    rows, last = [], {}
    for name in policies:
        for n in s["sizes"]:
            if name == "centralized_llm" and n > ctx.llm_max_agents:
                skipped.append(f"centralized_llm at N={n} (> llm_max_agents={ctx.llm_max_agents})")
                continue
            trials = 1 if name == "centralized_llm" else s["trials"]
            try:
                rollout, metrics, _ = fly_policy(ctx, name, [schedule] * trials, n_agents=n,
                                                 duration=s["duration"], settle=s["settle"])
            except LLMUnavailable as err:
                skipped.append(f"centralized_llm at N={n}: {err}")
                continue
            last[name] = (n, rollout)
            rows += [{"policy": name, "n_agents": n, "trial": t,
                      **{k: m[k] for k in ("heading_error_deg", "velocity_variance", "fragments",
                                           "mean_speed", "nn_cv")}}
                     for t, m in enumerate(metrics)]
    write_csv(out / "scalability.csv", rows)

    def med(name, n, key):
        return median([r[key] for r in rows if r["policy"] == name and r["n_agents"] == n])

    flown = [p for p in policies if any(r["policy"] == p for r in rows)]
    save_figure(_scalability_figure(flown, med, last, sizes=s["sizes"], dt=ctx.env["dt"]),
                out / "scalability.png")
    table = markdown_table(["policy", *[f"N={n}" for n in s["sizes"]]],
                           [[p, *[f"{fmt_cell(med(p, n, 'heading_error_deg'))}° / "
                                  f"{fmt_cell(med(p, n, 'fragments'))}" for n in s["sizes"]]]
                            for p in flown])
    body = (f'"go east", {s["duration"]:g} s flights, metrics over the last {s["settle"]:g} s, '
            f'{s["trials"]} trial(s) per N (the LLM: 1). Cells: median heading error / '
            f"fragments.\n\n{table}\n\n![scalability](scalability/scalability.png)\n\n"
            + skipped_note(skipped)
            + comparison_table([
                Comparison("COMPASS median heading error, N = 8", med("compass", 8, "heading_error_deg")
                           if 8 in s["sizes"] else None, 2.79),
                Comparison("COMPASS median heading error, N = 1024",
                           med("compass", 1024, "heading_error_deg") if 1024 in s["sizes"] else None,
                           0.34),
                Comparison("language-only ablation, N = 64: fragments",
                           med("language_only", 64, "fragments") if 64 in s["sizes"] else None,
                           15, unit="")])
            + reference_block("scalability"))
    return Section("scalability", "Scalability", body)


def _scalability_figure(flown: list[str], med, last: dict, *, sizes, dt: float):
    """Metrics against N per policy (top) and each policy's largest flight (bottom)."""
    fig, axes = plt.subplots(2, max(3, len(flown)), figsize=(4 * max(3, len(flown)), 7.5),
                             constrained_layout=True)
    for ax, key, log in zip(axes[0], ("velocity_variance", "heading_error_deg", "fragments"),
                            (True, True, False)):
        for name in flown:
            ns = [n for n in sizes if med(name, n, key) is not None]
            ax.plot(ns, [max(med(name, n, key), 1e-6) if log else med(name, n, key) for n in ns],
                    "o-", label=name)
        ax.set_xscale("log", base=2)
        if log:
            ax.set_yscale("log")
        ax.set_xlabel("N")
        ax.set_title(key)
    axes[0][0].legend(fontsize=8)
    for ax in axes[0][3:]:
        ax.axis("off")
    for ax, name in zip(axes[1], flown):
        n, rollout = last[name]
        traj = Trajectory.from_rollout(rollout, dt=dt, fleet=0)
        snaps = np.linspace(0, traj.pos.shape[0] - 1, 3).astype(int)
        for k in snaps:
            ax.scatter(traj.pos[k, :, 0], traj.pos[k, :, 1], s=2, c="k")
        com = traj.pos.mean(axis=1)
        ax.plot(com[:, 0], com[:, 1], color="red")
        ax.plot(com[snaps, 0], com[snaps, 1], "x", color="red")
        ax.set_aspect("equal")
        ax.set_title(f"{name}, N = {n}")
    for ax in axes[1][len(flown):]:
        ax.axis("off")
    return fig


# ----------------------------------------------------------------------------- delays
def delays(ctx: EvalContext) -> Section:
    """Robustness to communication faults (beyond the paper): every message from another
    robot delayed by k control steps, or lost with probability p (:mod:`compass_rl.evaluation.faults`)."""
    s = ctx.settings
    out = ctx.folder("delays")
    schedule = make_schedule(command="go east")
    policy = ctx.trained(ctx.require_checkpoint(), list(schedule.commands))

    if not isinstance(policy.backbone, MASTPolicy):
        return Section("delays", "Communication faults",
                       f"Not flown: the checkpoint's backbone is {policy.label}; faults are "
                       "modelled for MAST messages.\n\n")
    settings = [("delay", k, FaultConfig(delay_steps=k, seed=ctx.seed)) for k in s["delays"]]
    settings += [("loss", p, FaultConfig(loss=p, seed=ctx.seed)) for p in s["losses"]]
    rows = []
    try:
        for kind, value, config in settings:
            policy.backbone.channel = FaultyChannel(config)
            _, metrics, _ = fly_policy(ctx, "compass", [schedule] * s["trials"],
                                       n_agents=s["n_agents"], duration=s["duration"],
                                       settle=s["settle"])
            rows += [{"fault": kind, "value": value, "trial": t,
                      "heading_error_deg": m["heading_error_deg"], "fragments": m["fragments"]}
                     for t, m in enumerate(metrics)]
    finally:
        policy.backbone.channel = None
    write_csv(out / "delays.csv", rows)
    fig, axes = plt.subplots(2, 2, figsize=(9, 6), constrained_layout=True)
    for col, (kind, label) in enumerate((("delay", "delay k [control steps]"),
                                          ("loss", "message loss p"))):
        values = s["delays"] if kind == "delay" else s["losses"]
        for row, key in enumerate(("heading_error_deg", "fragments")):
            axes[row][col].plot(values, [median(r[key] for r in rows if r["fault"] == kind
                                                and r["value"] == v) for v in values], "o-")
            axes[row][col].set_xlabel(label)
            axes[row][col].set_ylabel(key)
    save_figure(fig, out / "delays.png")

    def cell(kind, v):
        mine = [r for r in rows if r["fault"] == kind and r["value"] == v]
        return (f"{fmt_cell(median(r['heading_error_deg'] for r in mine))}° / "
                f"{fmt_cell(median(r['fragments'] for r in mine))}")

    body = (f'"go east", N = {s["n_agents"]}, {s["trials"]} trial(s), {s["duration"]:g} s, '
            f'settled over the last {s["settle"]:g} s. Cells: median heading error / '
            "fragments. A delayed message is the sender's MAST key and value of that layer as "
            "computed k steps before; displacements are measured on reception; a robot's own "
            "token is never delayed or lost.\n\n"
            + markdown_table(["delay k", *map(str, s["delays"])],
                             [["COMPASS", *[cell("delay", k) for k in s["delays"]]]]) + "\n\n"
            + markdown_table(["loss p", *map(str, s["losses"])],
                             [["COMPASS", *[cell("loss", p) for p in s["losses"]]]])
            + "\n\n![delays](delays/delays.png)\n\n")
    return Section("delays", "Communication faults (beyond the paper)", body)



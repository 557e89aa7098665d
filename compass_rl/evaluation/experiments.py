"""The paper's experiments ("Results"), each a function ``(EvalContext) -> Section`` in
:data:`EXPERIMENTS`. Every experiment writes ``<name>.csv`` and PNG figures into its own
folder; every policy is flown from the same seeded initial conditions.
"""

from __future__ import annotations

import dataclasses
from typing import Callable

import numpy as np

from compass_rl.config import Command, CommandSchedule
from compass_rl.language.corpus import build_corpus
from compass_rl.config import command_for
from compass_rl.evaluation.ceiling_experiment import ceiling
from compass_rl.evaluation.engine_table import cardinal_pick, engines
from compass_rl.envs.builders import make_schedule
from compass_rl.evaluation.evaluate import (Comparison, EvalContext, Section, comparison_table,
                                   fly_policy, fmt_cell, markdown_table, mean_speed_series,
                                   median, reference_block, seeded_pick, write_csv)
from compass_rl.evaluation.fleet_experiments import delays, scalability
from compass_rl.evaluation.gate_experiment import confidence
from compass_rl.evaluation.llm_controller import LLMUnavailable
from compass_rl.evaluation.metrics import Trajectory, nn_cv_series
from compass_rl.evaluation.plots import plt, save_figure
from compass_rl.language.draws import balanced_pick
from compass_rl.checkpoint import load_checkpoint, RUN_KEYS
from compass_rl.evaluation.diagnostics import command_spread, feedback_sensitivity
from compass_rl.envs import make_env

DIRECTION_COLOURS = {0.0: "tab:blue", 90.0: "tab:orange", 180.0: "tab:green", 270.0: "tab:red"}


def _settled_heading(rollout, fleet: int, dt: float, settle: float) -> float:
    vel = rollout["next", "agents", "velocity"][fleet].cpu().numpy()
    window = vel[-max(1, int(round(settle / dt))):].mean(axis=(0, 1))
    return float(np.mod(np.degrees(np.arctan2(window[0], window[1])), 360.0))


# ----------------------------------------------------------------------------- stop switch
def stop_switch(ctx: EvalContext) -> Section:
    """"go east" then "stop": |COMPASS - expert| mean fleet speed over time, residual drift."""
    s = ctx.settings
    out = ctx.folder("stop_switch")
    schedule = make_schedule(command="go east", switch_to="stop", switch_at=s["switch_at"])
    speeds = {}
    for name in ("compass", "expert"):
        rollout, _, _ = fly_policy(ctx, name, [schedule] * s["trials"], n_agents=s["n_agents"],
                                   duration=s["duration"], settle=s["settle"])
        speeds[name] = np.stack([mean_speed_series(rollout, b) for b in range(s["trials"])])
    times = (np.arange(speeds["compass"].shape[1]) + 1) * ctx.env["dt"]
    diff = np.abs(speeds["compass"] - speeds["expert"])
    tail = times > times[-1] - s["settle"]
    drift = {k: float(v[:, tail].mean()) for k, v in speeds.items()}
    write_csv(out / "stop_switch.csv", [
        {"time": float(t), "compass_speed": float(c), "expert_speed": float(e), "abs_diff": float(d)}
        for t, c, e, d in zip(times, speeds["compass"].mean(0), speeds["expert"].mean(0),
                              diff.mean(0))])
    fig, ax = plt.subplots(figsize=(7, 3.5), constrained_layout=True)
    ax.plot(times, diff.mean(0), color="tab:green", label="|COMPASS - expert|")
    ax.fill_between(times, diff.mean(0) - diff.std(0), diff.mean(0) + diff.std(0),
                    color="tab:green", alpha=0.2)
    ax.axvline(s["switch_at"], color="0.5", linestyle="--", label='"stop"')
    ax.set_xlabel("time [s]")
    ax.set_ylabel("mean fleet speed difference [m/s]")
    ax.legend(fontsize=8)
    save_figure(fig, out / "stop_switch.png")
    body = (f'"go east" for {s["switch_at"]:g} s, then "stop" (programs of "stop" read from the '
            f'switch on), N = {s["n_agents"]}, {s["trials"]} trials, {s["duration"]:g} s.\n\n'
            + markdown_table(["policy", f"residual speed, last {s['settle']:g} s [m/s]"],
                             [[k, v] for k, v in drift.items()])
            + "\n\n![stop switch](stop_switch/stop_switch.png)\n\n"
            + comparison_table([Comparison("residual drift speed after stop", drift["compass"], 0.2,
                                           unit=" m/s")])
            + reference_block("stop_switch"))
    return Section("stop_switch", "Stop switch", body)


# ----------------------------------------------------------------------------- generalization
def generalization(ctx: EvalContext) -> Section:
    """Per-class median settled heading error at N = 64 on cardinal commands."""
    s = ctx.settings
    out = ctx.folder("generalization")
    corpus = build_corpus(0)
    classes = s.get("classes") or _trained_classes(ctx)
    trained = [k for k in classes if k != "hold"]
    pools = {
        "in-training templates": [p for p in corpus.select(split="test")
                                  if p.klass in trained and not p.heldout_template],
        "held-out templates": [p for p in corpus.select(split="test")
                               if p.klass in trained and p.heldout_template],
        "concept": corpus.select(split="test", klass="vague"),
    }
    rows = []
    for category, pool in pools.items():
        prompts = cardinal_pick(pool, s["per_direction"], ctx.seed)
        commands = [command_for(p).commands[0] for p in prompts]
        rollout, metrics, _ = fly_policy(ctx, "compass", [command_for(p) for p in prompts],
                                         n_agents=s["n_agents"], duration=s["duration"],
                                         settle=s["settle"], commands=commands)
        for b, (p, m) in enumerate(zip(prompts, metrics)):
            rows.append({"category": category, "prompt": p.text, "commanded": p.heading,
                         "settled_heading": _settled_heading(rollout, b, ctx.env["dt"], s["settle"]),
                         "heading_error_deg": m["heading_error_deg"], "fragments": m["fragments"]})
    write_csv(out / "generalization.csv", rows)
    fig, (ax, ax_p) = plt.subplots(1, 2, figsize=(10, 4), constrained_layout=True,
                                   gridspec_kw={"width_ratios": (1.4, 1)})
    ax_p.remove()
    ax_p = fig.add_subplot(1, 2, 2, projection="polar")
    names = list(pools)
    errs = [[r["heading_error_deg"] for r in rows if r["category"] == c] for c in names]
    ax.boxplot(errs, tick_labels=names, showfliers=False)
    jitter = np.random.default_rng(0)
    for i, c in enumerate(names):
        for r in (r for r in rows if r["category"] == c):
            ax.scatter(i + 1 + jitter.uniform(-0.15, 0.15), r["heading_error_deg"], s=12,
                       color=DIRECTION_COLOURS[r["commanded"]], zorder=3)
    ax.set_ylabel("settled heading error [deg]")
    ax_p.set_theta_zero_location("N")
    ax_p.set_theta_direction(-1)
    for r in (r for r in rows if r["category"] == "concept"):
        ax_p.annotate("", xy=(np.radians(r["settled_heading"]), 1.0), xytext=(0, 0),
                      arrowprops={"arrowstyle": "->", "color": DIRECTION_COLOURS[r["commanded"]]})
    ax_p.set_yticks([])
    ax_p.set_title("concept commands: settled headings")
    save_figure(fig, out / "generalization.png")
    table = markdown_table(["category", "flights", "median heading error [deg]", "one fragment"],
                           [[c, len(e), median(e),
                             f"{np.mean([r['fragments'] == 1 for r in rows if r['category'] == c]):.0%}"]
                            for c, e in zip(names, errs)])
    body = (f"N = {s['n_agents']}, {s['per_direction']} flights per cardinal direction and "
            f"category, {s['duration']:g} s, settled over the last {s['settle']:g} s; test-split "
            f"prompts of the classes {trained} (never trained on) and the concept prompts.\n\n"
            f"{table}\n\n![generalization](generalization/generalization.png)\n\n"
            + comparison_table([Comparison(f"median heading error, {c}", median(e), ref)
                                for c, e, ref in zip(names, errs, (1.0, 1.9, 5.7))])
            + reference_block("generalization"))
    return Section("generalization", "Command generalization", body)


def _trained_classes(ctx: EvalContext) -> list[str]:
    return list(load_checkpoint(ctx.require_checkpoint(), expect=RUN_KEYS)["config"]["data"]["classes"])


# ----------------------------------------------------------------------------- 16-point rose
def rose16_prompts(corpus, trials: dict[str, int], seed: int) -> dict[str, list]:
    """The 16-point rose's test prompts per direction family, ``trials[family]`` of each
    spread evenly over the family's headings (the 16-point rose's sectors for the secondary
    intercardinals, 45° sectors for the others)."""
    test = corpus.select(split="test")
    plain = [p for p in test if p.klass == "plain" and not p.heldout_template]
    pools = {
        "cardinals (trained)": [p for p in plain if p.heading % 90 == 0],
        "intercardinals (trained)": [p for p in plain if p.heading % 90 == 45],
        "secondary intercardinals (zero-shot)": corpus.select(split="test", klass="secondary"),
        "numeric bearings (zero-shot)": [p for p in test if p.klass == "numeric"
                                         and p.heldout_template],
    }
    return {family: balanced_pick(pool, trials[family.split(" (")[0]], seed,
                                  sectors=16 if family.startswith("secondary") else 8)
            for family, pool in pools.items()}


def rose16(ctx: EvalContext) -> Section:
    """The 16-point wrapper, zero-shot: secondary intercardinals and held-out bearings."""
    s = ctx.settings
    out = ctx.folder("rose16")
    families = rose16_prompts(build_corpus(0), s["trials"], ctx.seed)
    rows = []
    for family, prompts in families.items():
        commands = [command_for(p).commands[0] for p in prompts]
        rollout, metrics, _ = fly_policy(ctx, "compass", [command_for(p) for p in prompts],
                                         n_agents=s["n_agents"], duration=s["duration"],
                                         settle=s["settle"], commands=commands, rose=16)
        for b, (p, m) in enumerate(zip(prompts, metrics)):
            rows.append({"family": family, "prompt": p.text, "commanded": p.heading,
                         "settled_heading": _settled_heading(rollout, b, ctx.env["dt"], s["settle"]),
                         "heading_error_deg": m["heading_error_deg"],
                         "in_sector": bool(m["heading_error_deg"] <= 11.25)})
    write_csv(out / "rose16.csv", rows)
    secondary = [r for r in rows if r["family"].startswith("secondary")]
    headings = sorted({r["commanded"] for r in secondary})
    fig, axes = plt.subplots(2, 4, figsize=(12, 6.5), subplot_kw={"projection": "polar"},
                             constrained_layout=True)
    for ax, h in zip(axes.flat, headings):
        ax.set_theta_zero_location("N")
        ax.set_theta_direction(-1)
        ax.bar(np.radians(h), 1.0, width=np.radians(22.5), color="0.85")
        errs = []
        for r in (r for r in secondary if r["commanded"] == h):
            ax.annotate("", xy=(np.radians(r["settled_heading"]), 0.9), xytext=(0, 0),
                        arrowprops={"arrowstyle": "->", "color": "red"})
            errs.append(r["heading_error_deg"])
        ax.set_yticks([])
        ax.set_title(f"{h:g}°: {np.mean(errs):.1f} ± {np.std(errs):.1f}°", fontsize=9)
    for ax in axes.flat[len(headings):]:
        ax.axis("off")
    save_figure(fig, out / "rose16.png")
    table = []
    for family in families:
        e = [r["heading_error_deg"] for r in rows if r["family"] == family]
        sector = ("N/A" if family.startswith("numeric") else
                  f"{np.mean([r['in_sector'] for r in rows if r['family'] == family]):.0%}")
        table.append([family, len(e), sector, median(e)])
    sec_err = [r["heading_error_deg"] for r in secondary]
    per_dir = [[f"{h:g}°", float(np.mean([r["heading_error_deg"] for r in secondary
                                            if r["commanded"] == h])),
                float(np.std([r["heading_error_deg"] for r in secondary if r["commanded"] == h]))]
               for h in headings]
    body = (f"The 16-point wrapper (never trained on), N = {s['n_agents']}, {s['duration']:g} s "
            f"flights, settled over the last {s['settle']:g} s; in sector: within ±11.25°.\n\n"
            + markdown_table(["direction family", "trials", "in sector", "median error [deg]"],
                             table)
            + f"\n\nSecondary intercardinals: mean ± std error {np.mean(sec_err):.2f}° ± "
              f"{np.std(sec_err):.2f}°.\n\n"
            + markdown_table(["secondary direction", "mean error [deg]", "std [deg]"], per_dir)
            + "\n\n![16-point rose](rose16/rose16.png)\n\n"
            + comparison_table(
                [Comparison(f"{row[0]}: median error", row[3], ref)
                 for row, ref in zip(table, (1.1, 1.2, 7.7, 2.0))]
                + [Comparison("secondary intercardinals: in sector",
                              100 * float(np.mean([r["in_sector"] for r in secondary])), 75,
                              unit="%", higher_is_better=True),
                   Comparison("secondary intercardinals: mean error", float(np.mean(sec_err)),
                              7.96)])
            + reference_block("rose16"))
    return Section("rose16", "Generalisation to the 16-point rose and numeric bearings", body)


# ----------------------------------------------------------------------------- diversity
def diversity(ctx: EvalContext) -> Section:
    """Structured diversity: the same hard (vague) prompt, four hard phrasings, or four phrasings
    of which one (a quarter of the fleet) is easy."""
    s = ctx.settings
    out = ctx.folder("diversity")
    corpus = build_corpus(0)
    heading, klass = float(s["heading"]), s.get("hard_class", "vague")
    hard = seeded_pick([p for p in corpus.select(split="test", klass=klass)
                        if p.heading == heading and p.template == 0], 4, ctx.seed)
    if len(hard) < 4:
        raise ValueError(f"diversity.heading={heading:g} has fewer than 4 {klass} phrasings "
                         "(test split, first template): use a cardinal or intercardinal "
                         "heading and diversity.hard_class vague or clock")
    easy = next(p for p in corpus.select(split="test", klass="plain")
                if p.heading == heading and not p.heldout_template)
    setups = {f"same {klass} prompt": [hard[0]] * 4, f"four {klass} phrasings": hard,
              "four phrasings, one easy": [easy, *hard[1:]]}
    rows = []
    for setup, phrasing in setups.items():
        for n in s["sizes"]:
            index = tuple(phrasing[i % 4].index for i in range(n))
            mixed = CommandSchedule.constant(Command(text=phrasing[0].text, heading=heading,
                                                     speed=phrasing[0].speed, prompt_index=index))
            commands = [command_for(p).commands[0] for p in dict.fromkeys(phrasing)]
            rollout, metrics, _ = fly_policy(ctx, "compass", [mixed] * s["trials"], n_agents=n,
                                             duration=s["duration"], settle=s["settle"],
                                             commands=commands)
            for t, m in enumerate(metrics):
                rows.append({"setup": setup, "n_agents": n, "trial": t,
                             "com_speed": _com_speed(rollout, t),
                             "heading_error_deg": m["heading_error_deg"]})
    write_csv(out / "diversity.csv", rows)
    fig, (ax_s, ax_h) = plt.subplots(1, 2, figsize=(10, 3.8), constrained_layout=True)
    for setup in setups:
        ns = s["sizes"]
        ax_s.plot(ns, [median(r["com_speed"] for r in rows if r["setup"] == setup
                              and r["n_agents"] == n) for n in ns], "o-", label=setup)
        ax_h.plot(ns, [median(r["heading_error_deg"] for r in rows if r["setup"] == setup
                              and r["n_agents"] == n) for n in ns], "o-", label=setup)
    for ax, label in ((ax_s, "median COM speed [m/s]"), (ax_h, "median settled heading error [deg]")):
        ax.set_xscale("log", base=2)
        ax.set_xlabel("N")
        ax.set_ylabel(label)
    ax_s.legend(fontsize=8)
    save_figure(fig, out / "diversity.png")
    def cell(setup, n):
        mine = [r for r in rows if r["setup"] == setup and r["n_agents"] == n]
        return (f"{fmt_cell(median(r['com_speed'] for r in mine))} m/s / "
                f"{fmt_cell(median(r['heading_error_deg'] for r in mine))}°")

    table = markdown_table(["setup", *[f"N={n}" for n in s["sizes"]]],
                           [[k, *[cell(k, n) for n in s["sizes"]]] for k in setups])
    body = (f"Heading {heading:g}°; {klass} phrasings {[p.text for p in hard]}, easy phrasing "
            f"{easy.text!r}; robot i reads phrasing i mod 4; {s['trials']} trials per N, "
            f"{s['duration']:g} s. Cells: median COM speed over the flight / median settled "
            f"heading error.\n\n{table}\n\n![diversity](diversity/diversity.png)\n\n"
            + reference_block("diversity"))
    return Section("diversity", "Structured diversity", body)


def _com_speed(rollout, fleet: int) -> float:
    """Speed of the centre of mass, averaged over the flight."""
    vel = rollout["next", "agents", "velocity"][fleet]
    return float(vel.mean(1).norm(dim=-1).mean())


# ----------------------------------------------------------------------------- centralised LLM
def centralized_llm(ctx: EvalContext) -> Section:
    """The LLM controller's three prompts over growing N against COMPASS (same ICs)."""
    s = ctx.settings
    out = ctx.folder("centralized_llm")
    if ctx.llm_config is None:
        return Section("centralized_llm", "Centralised LLM controller",
                       "Not flown: no llm.model configured (see README \"Baselines\").\n\n"
                       + reference_block("centralized_llm"))
    schedule = make_schedule(command="go east")
    rows = []
    for n in s["sizes"]:
        rollout, _, _ = fly_policy(ctx, "compass", [schedule], n_agents=n,
                                   duration=s["duration"], settle=s["duration"])
        cv = float(nn_cv_series(Trajectory.from_rollout(rollout, dt=ctx.env["dt"])).mean())
        rows.append({"policy": "compass", "n_agents": n, "nn_cv": cv, "retries": 0,
                     "failed_queries": 0, "mean_latency_s": None, "error": ""})
        for prompt in s["prompts"]:
            llm = dataclasses.replace(ctx.llm_config, prompt=prompt)
            local = dataclasses.replace(ctx, llm_config=llm)
            try:
                rollout, _, policy = fly_policy(local, "centralized_llm", [schedule], n_agents=n,
                                                duration=s["duration"], settle=s["duration"])
            except (LLMUnavailable, ValueError) as err:
                rows.append({"policy": f"llm/{prompt}", "n_agents": n, "nn_cv": None,
                             "retries": None, "failed_queries": None, "mean_latency_s": None,
                             "error": str(err)})
                continue
            cv = float(nn_cv_series(Trajectory.from_rollout(rollout, dt=ctx.env["dt"])).mean())
            rep = policy.report()
            rows.append({"policy": f"llm/{prompt}", "n_agents": n, "nn_cv": cv,
                         "retries": rep["retries"], "failed_queries": rep["failed_queries"],
                         "mean_latency_s": rep["mean_latency_s"], "error": ""})
    write_csv(out / "centralized_llm.csv", rows)
    fig, axes = plt.subplots(1, 3, figsize=(12, 3.5), constrained_layout=True)
    for policy in dict.fromkeys(r["policy"] for r in rows):
        mine = [r for r in rows if r["policy"] == policy and r["nn_cv"] is not None]
        for ax, key in zip(axes, ("nn_cv", "retries", "mean_latency_s")):
            pts = [(r["n_agents"], r[key]) for r in mine if r[key] is not None]
            if pts:
                ax.plot(*zip(*pts), "o-", label=policy)
    for ax, key in zip(axes, ("NN-distance CV (flight mean)", "wrong-reply retries", "latency [s]")):
        ax.set_xlabel("N")
        ax.set_title(key)
    axes[0].legend(fontsize=8)
    save_figure(fig, out / "centralized_llm.png")
    table = markdown_table(["policy", "N", "NN CV", "retries", "failed queries", "latency [s]",
                            "error"],
                           [[r["policy"], r["n_agents"], r["nn_cv"], r["retries"],
                             r["failed_queries"], r["mean_latency_s"], r["error"][:80]]
                            for r in rows])
    body = (f"Model {ctx.llm_config.model!r} at {ctx.llm_config.base_url}, a query every "
            f"{ctx.llm_config.control_every} control steps, up to {ctx.llm_config.max_retries} "
            f"retries; \"go east\", {s['duration']:g} s.\n\n{table}\n\n"
            "![centralised LLM](centralized_llm/centralized_llm.png)\n\n"
            + reference_block("centralized_llm"))
    failed = [r["error"] for r in rows if r["policy"] != "compass" and r["nn_cv"] is None]
    flown = [r for r in rows if r["policy"] != "compass" and r["nn_cv"] is not None]
    no_data = "" if flown or not failed else f"every LLM flight failed: {failed[0][:160]}"
    return Section("centralized_llm", "Centralised LLM controller", body, no_data=no_data)


# ----------------------------------------------------------------------------- feedback loop
def feedback(ctx: EvalContext) -> Section:
    """What the loop moves: per test prompt of each moving class, how far f = rest + ψ(π)
    moves z from z(rest), how far z moves per unit change of π, and the action change."""
    s = ctx.settings
    out = ctx.folder("feedback")
    corpus = build_corpus(0)
    prompts = [p for k in _trained_classes(ctx) if k != "hold"
               for p in balanced_pick(corpus.select(split="test", klass=k), s["per_class"],
                                      ctx.seed)]
    commands = [command_for(p).commands[0] for p in prompts]
    policy = ctx.trained(ctx.require_checkpoint(), commands, engine_dtype=s.get("engine_dtype"))
    title = "What the feedback loop moves"
    if policy.stage != "loop":
        return Section("feedback", title, f"Not measured: the checkpoint is a {policy.stage}-"
                       "stage policy (no feedback loop); pass a `stage=loop` checkpoint.")
    period = policy.reason_every * ctx.env["dt"]
    if not (s["duration"] > period and s["eps"] > 0):
        raise ValueError(f"feedback.duration={s['duration']} and feedback.eps={s['eps']}: the "
                         f"flight must outlast one reasoning period ({period:g} s) and eps "
                         "must be > 0 (e.g. 8.0 and 0.01)")
    rows = []
    for p in prompts:
        env = make_env(config=ctx.env_config(s["n_agents"], 1), schedule=command_for(p))
        stats = feedback_sensitivity(policy, env, duration=s["duration"], eps=s["eps"],
                                     seed=ctx.seed)
        rows.append({"class": p.klass, "prompt": p.text, **stats})
    spread = command_spread(policy, [p.index for p in prompts])
    psi_out = float(policy.feedback.net[-1].weight.detach().norm())
    write_csv(out / "feedback.csv", rows)
    _feedback_figure(rows, spread, out / "feedback.png")
    table = markdown_table(
        ["class", "prompt", "|π|", "|ψ(π)| (rest token)", "f's elements off rest",
         "|Δz| from the loop (|z|)", "|Δz| / |Δπ|", "action change [m/s²]"],
        [[r["class"], r["prompt"], r["pi_norm"], f"{fmt_cell(r['feedback_norm'])} "
          f"({fmt_cell(r['rest_norm'])})", f"{r['f_resolved']:.1%}",
          f"{fmt_cell(r['dz_feedback'])} "
          f"({fmt_cell(r['z_norm'])})", r["dz_dpi"], r["action_change"]] for r in rows])
    dtype = policy.reasoner.engine.precision
    body = (f"N = {s['n_agents']}, {s['duration']:g} s per prompt (test split, never trained "
            f"on), the LM in {dtype}, every reasoning step after the first, medians over "
            "robots and steps. f's elements off rest: the share of the feedback token's "
            f"elements that differ from the rest token's in {dtype}, as the LM reads f. "
            "|Δz| from the loop: z read with f = rest + ψ(π) against z with f at rest (the "
            f"language stage's reading); |Δz| / |Δπ|: z's move under a random change of π of "
            f"{100 * s['eps']:g} % of its norm; action change: the backbone's acceleration "
            "from the two z in the same state. The median distance between the z of two of these "
            f"prompts is {spread:.3g}; ψ's output layer has norm {psi_out:.3g} (0 when the "
            f"loop stage starts).\n\n{table}\n\n![feedback](feedback/feedback.png)\n\n")
    return Section("feedback", title, body)


def _feedback_figure(rows: list[dict], spread: float, path) -> None:
    """Per prompt: the loop's move of z and z's move per unit of π, against the spread."""
    fig, ax = plt.subplots(figsize=(8, 3.8), constrained_layout=True)
    x = np.arange(len(rows))
    for shift, key, label in ((-0.2, "dz_feedback", "|z(rest + ψ(π)) − z(rest)|"),
                              (0.2, "dz_dpi", "|Δz| / |Δπ|")):
        ax.bar(x + shift, [r[key] for r in rows], width=0.4, label=label)
    ax.axhline(spread, color="0.3", linestyle="--", label="median |z| distance between prompts")
    ax.set_xticks(x, [r["class"] for r in rows], rotation=30, fontsize=8)
    ax.set_yscale("log")
    ax.legend(fontsize=8)
    save_figure(fig, path)


#: Experiment name -> function (``experiment=<name>``; ``all`` runs them in this order).
EXPERIMENTS: dict[str, Callable[[EvalContext], Section]] = {
    "scalability": scalability,
    "centralized_llm": centralized_llm,
    "diversity": diversity,
    "generalization": generalization,
    "stop_switch": stop_switch,
    "rose16": rose16,
    "ceiling": ceiling,
    "engines": engines,
    "delays": delays,
    "feedback": feedback,
    "confidence": confidence,
}

"""Evaluation in one place: a trained policy on its run's validation and test flights
(:func:`evaluate`, per class and per template split), and the machinery of the report:
which policies fly, flying them from the same initial conditions, memory estimates, tables
and the paper's reference numbers.

An experiment (:mod:`compass_rl.evaluation.experiments`) is a function of an :class:`EvalContext`
that writes CSV and PNG files into its own folder and returns a markdown
:class:`Section`; ``recipes/evaluate.py`` runs one or all and writes ``report.md``.
"""

from __future__ import annotations

import csv
import dataclasses
import io
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from compass_rl.evaluation.confidence import flight_intervals
from compass_rl.config import Command, CommandSchedule, EnvConfig, ExpertConfig
from compass_rl.language.corpus import build_corpus, Prompt
from compass_rl.config import command_for
from compass_rl.evaluation.flight import (POLICY_BUILDERS, FlightSetup, fly_and_score, make_flight_policy,
                               summarise)
from compass_rl.io import write_text_atomic
from compass_rl.evaluation.llm_controller import LLMControllerConfig
from compass_rl.language.draws import draw_prompts
from compass_rl.policies import load_trained_policy
from compass_rl.precision import without_lm_gradients

#: The paper's published numbers, cited per experiment (``report.md`` prints them beside ours).
PAPER_REFERENCE: dict[str, list[tuple[str, str]]] = {
    "scalability": [
        ("COMPASS median heading error, N = 8", "2.79°"),
        ("COMPASS median heading error, N = 1024", "0.34°"),
        ("language-only ablation, N = 64: fragments", "15"),
        ("language-only ablation, N = 64: mean speed", "2.5 m/s"),
    ],
    "generalization": [
        ("median heading error, in-training templates (16 flights)", "1.0°"),
        ("median heading error, held-out templates (16 flights)", "1.9°"),
        ("median heading error, concept prompts (16 flights)", "5.7°"),
    ],
    "stop_switch": [("residual drift speed after stop", "0.2 m/s")],
    "rose16": [
        ("cardinals (trained): trials / in sector / median error", "20 / 100% / 1.1°"),
        ("intercardinals (trained): trials / in sector / median error", "20 / 100% / 1.2°"),
        ("secondary intercardinals (zero-shot): trials / in sector / median error",
         "24 / 75% / 7.7°"),
        ("numeric bearings (zero-shot): trials / median error", "16 / 2.0°"),
        ("secondary intercardinals: mean ± std error", "7.96° ± 4.41°"),
    ],
    "engines": [
        ("Qwen3-0.6B (ref): ℓ / d_LM / err. (v. ref) / latency / VRAM",
         "28 / 1024 / 1.00 / 3.7 s / 1.2 GB"),
        ("Qwen3-1.7B: ℓ / d_LM / err. (v. ref) / latency / VRAM",
         "28 / 2048 / 0.80 / 4.0 s / 3.3 GB"),
        ("Qwen3-4B: ℓ / d_LM / err. (v. ref) / latency / VRAM",
         "36 / 2560 / 0.65 / 5.0 s / 7.7 GB"),
    ],
    "diversity": [("finding", ("mixed phrasings with one easy phrasing recover heading and "
                               "speed; same or all-vague phrasings do not"))],
    "centralized_llm": [("finding", ("wrong-count retries grow with N; NN-distance CV worse "
                                     "than COMPASS"))],
}
PAPER_CITATION = ("COMPASS paper, \"Results\" (Claude Opus 4.8 as the centralised LLM; "
                  "Qwen3-1.7B at ℓ = 27 as the engine; RTX A5000)")


@dataclass(frozen=True)
class Comparison:
    """One of our numbers against the paper's for the same cell.

    Attributes:
        quantity: what is compared.
        ours: our value (``None``: not measured).
        paper: the paper's value.
        unit: printed after both.
        higher_is_better: False for errors and drift, True for rates.
    """

    quantity: str
    ours: float | None
    paper: float
    unit: str = "°"
    higher_is_better: bool = False

    def verdict(self) -> str:
        if self.ours is None:
            return "not measured"
        if abs(self.ours - self.paper) <= 0.05 * abs(self.paper):
            return "on par"
        better = self.ours > self.paper if self.higher_is_better else self.ours < self.paper
        return "better than the paper" if better else "**worse than the paper**"


def comparison_table(comparisons: list[Comparison]) -> str:
    """Ours against the paper, with a verdict per row (the report says where we are worse)."""
    if not comparisons:
        return ""
    return "Ours against the paper:\n\n" + markdown_table(
        ["quantity", "ours", "paper", "verdict"],
        [[c.quantity, "-" if c.ours is None else f"{c.ours:.3g}{c.unit}",
          f"{c.paper:g}{c.unit}", c.verdict()] for c in comparisons]) + "\n\n"


@dataclass(frozen=True)
class Section:
    """One experiment's part of ``report.md``.

    Attributes:
        name: the experiment's name (its folder).
        title: the section's heading.
        body: the section's markdown.
        no_data: why the experiment produced no data although it was asked to fly (every
            flight failed); empty when it did. ``evaluate.py`` then exits with an error.
    """

    name: str
    title: str
    body: str
    no_data: str = ""


def no_data_message(sections: list[Section]) -> str | None:
    """One line naming the experiments that produced no data, or ``None`` when all did."""
    empty = [f"{s.name} ({s.no_data})" for s in sections if s.no_data]
    return f"no data from {'; '.join(empty)}" if empty else None


@dataclass(kw_only=True)
class EvalContext:
    """What every experiment reads.

    Attributes:
        out_dir: the run folder; each experiment writes into ``out_dir / <name>``.
        checkpoint: the COMPASS checkpoint (``None``: experiments that need it say so).
        baselines: ``{name: checkpoint}`` of trained ablations (``nocomm``,
            ``language_only``); a missing one is skipped and the report says so.
        llm_config: the centralised LLM controller's settings (``None``: not flown).
        llm_max_agents: largest N the LLM is flown at (larger N is skipped, reported).
        env: EnvConfig keys (dt, a_max, r_c, density, init_speed).
        expert_config: the expert's gains.
        settings: this experiment's settings (from the scale yaml).
        seed: base seed of every initial condition.
        hardware: one line describing the machine (for the report).
        progress: progress bars.
    """

    out_dir: Path
    checkpoint: str | None
    baselines: dict[str, str | None]
    llm_config: LLMControllerConfig | None
    llm_max_agents: int
    env: dict
    expert_config: ExpertConfig
    settings: dict
    seed: int = 0
    hardware: str = ""
    progress: bool = False
    _cache: dict = field(default_factory=dict, repr=False)

    def folder(self, name: str) -> Path:
        path = self.out_dir / name
        path.mkdir(parents=True, exist_ok=True)
        return path

    def env_config(self, n_agents: int, fleets: int) -> EnvConfig:
        return EnvConfig(n_agents=n_agents, batch_size=fleets, seed=self.seed, **self.env)

    def require_checkpoint(self) -> str:
        if not self.checkpoint:
            raise ValueError("this experiment flies COMPASS: pass checkpoint=<run>/checkpoints/"
                             "last.pt (recipes/dagger_bc.py writes it)")
        return self.checkpoint

    def trained(self, path: str, commands: list[Command], *, rose: int | None = None,
                engine_dtype: str | None = None):
        """A trained policy (cached per checkpoint, commands, wrapper and engine dtype;
        ``engine_dtype`` None: the checkpoint's)."""
        key = (path, tuple(c.text for c in commands), rose, engine_dtype)
        if key not in self._cache:
            self._cache.clear()  # one LM in memory at a time
            with without_lm_gradients():  # engine.dtype=auto: int8 on a CPU without bf16 units
                self._cache[key] = load_trained_policy(path, commands=commands, rose=rose,
                                                       engine_dtype=engine_dtype,
                                                       progress=self.progress)
        return self._cache[key]


def check_memory(*, n_agents: int, fleets: int, steps: int, width: int = 1500) -> None:
    """Refuse, before flying, a flight whose rollout would not fit in this machine's memory.

    The rollout keeps every step's per-robot entries (observation, state, action, and for
    COMPASS z, f and π: about ``width`` floats per robot-step).

    Raises:
        MemoryError: with the estimate and the memory available.
    """
    need = 2 * n_agents * fleets * steps * width * 4  # the state and its "next"
    try:
        avail = os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
    except (ValueError, OSError):
        return
    if need > 0.8 * avail:
        raise MemoryError(f"N={n_agents} x {fleets} fleets x {steps} steps needs ~{need / 2**30:.1f}"
                          f" GiB for the rollout but {avail / 2**30:.1f} GiB are free: lower N, "
                          "the fleets (trials) or the duration")


def fly_policy(ctx: EvalContext, name: str, schedules: list[CommandSchedule], *, n_agents: int,
               duration: float, settle: float, commands: list[Command] | None = None,
               rose: int | None = None, checkpoint: str | None = None):
    """Fly policy ``name`` with one fleet per schedule, from the shared seeded initial
    conditions (fleet ``b`` starts from seed ``(seed, b)`` whatever the policy).

    ``name``: ``compass``, ``expert``, ``centralized_llm`` or a baseline of ``ctx``;
    ``checkpoint`` flies that COMPASS checkpoint in place of ``ctx.checkpoint``.

    Returns:
        ``(rollout, per-fleet metrics, policy)``.
    """
    config = ctx.env_config(n_agents, len(schedules))
    steps = int(round(duration / config.dt))
    check_memory(n_agents=n_agents, fleets=len(schedules), steps=steps)
    if commands is None:
        commands = list({c.text: c for s in schedules for c in s.commands}.values())
    if name in POLICY_BUILDERS:  # the policies fly.py flies by name
        if name == "centralized_llm" and (len(schedules) != 1 or len(schedules[0].commands) != 1):
            raise ValueError("the centralised LLM flies one fleet under one command per flight")
        policy = make_flight_policy(name, FlightSetup(
            env_config=config, expert_config=ctx.expert_config, schedule=schedules[0],
            llm_config=ctx.llm_config))
    else:
        if name == "compass":
            path = checkpoint or ctx.require_checkpoint()
        else:
            path = ctx.baselines[name]
        policy = ctx.trained(path, commands, rose=rose)
    rollout, metrics = fly_and_score(policy, env_config=config, schedule=schedules,
                                     duration=duration, settle_window=settle,
                                     progress=ctx.progress)
    return rollout, metrics, policy


def available_baselines(ctx: EvalContext) -> tuple[list[str], list[str]]:
    """``(baselines with a checkpoint, notes on the ones skipped)``."""
    flown, skipped = [], []
    for name, path in ctx.baselines.items():
        if path:
            flown.append(name)
        else:
            skipped.append(f"{name} (no checkpoint given: baselines.{name}=<path>)")
    return flown, skipped


def write_csv(path: Path, rows: list[dict]) -> Path:
    """Rows of dicts as CSV (columns of the first row), atomically."""
    buf = io.StringIO()
    if rows:
        writer = csv.DictWriter(buf, fieldnames=list(rows[0]), extrasaction="ignore")
        writer.writeheader()
        writer.writerows(rows)
    return write_text_atomic(path, buf.getvalue())


def markdown_table(header: list[str], rows: list[list]) -> str:
    def cell(v):
        if v is None:
            return "-"
        if isinstance(v, float):
            return f"{v:.3g}" if abs(v) < 1000 else f"{v:.0f}"
        return str(v)

    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(cell(v) for v in row) + " |" for row in rows]
    return "\n".join(lines)


def reference_block(name: str) -> str:
    """The paper's numbers for experiment ``name`` as a cited markdown table."""
    rows = PAPER_REFERENCE.get(name)
    if not rows:
        return ""
    return ("Paper reference (copied from the " + PAPER_CITATION + "):\n\n"
            + markdown_table(["quantity", "paper"], [list(r) for r in rows]))


def median(values) -> float | None:
    values = [v for v in values if v is not None]
    return float(np.median(values)) if values else None


def mean_speed_series(rollout, fleet: int) -> np.ndarray:
    """Mean fleet speed over time ``[T]`` of one fleet (the robots' mean speed)."""
    vel = rollout["next", "agents", "velocity"][fleet]
    return vel.norm(dim=-1).mean(-1).cpu().numpy()


def seeded_pick(items: list, k: int, seed: int) -> list:
    """``k`` items drawn without replacement (all when fewer), reproducibly."""
    if len(items) <= k:
        return list(items)
    order = torch.randperm(len(items), generator=torch.Generator().manual_seed(seed))
    return [items[i] for i in sorted(order[:k].tolist())]


def fmt_cell(v) -> str:
    """A table cell: 3 significant digits, ``-`` for a missing value."""
    return "-" if v is None else f"{v:.3g}"


def skipped_note(notes: list[str]) -> str:
    """The report's line on what an experiment did not fly (empty when it flew everything)."""
    return ("Not flown: " + "; ".join(notes) + ".\n\n") if notes else ""


# ------------------------------------------------- a trained policy on its run's test flights


#: Evaluation flights are seeded apart from every training fleet.
EVAL_SEED_OFFSET = 10_000


def held_out_flights(cfg, device: str = "cpu") -> tuple[list[Prompt], EnvConfig]:
    """A run's test prompts and the env its validation and test flights fly in (on
    ``device``), from its config (the hydra config, or the resolved one a checkpoint
    stores): the flights its final evaluation scored, seeded by ``eval.seed`` (None: the
    run's seed), so that runs of other seeds can fly one seed's flights."""
    seed = cfg["eval"].get("seed")
    seed = cfg["seed"] if seed is None else seed
    prompts = draw_prompts(build_corpus(cfg["data"]["corpus_seed"]),
                           classes=list(cfg["data"]["classes"]), split="test",
                           per_class=cfg["data"]["test_prompts_per_class"], seed=seed)
    env = {k: cfg["env"][k] for k in ("dt", "a_max", "r_c", "density", "init_speed")}
    return prompts, EnvConfig(n_agents=cfg["eval"]["n_agents"], batch_size=1,
                              seed=EVAL_SEED_OFFSET + seed, device=device, **env)


@torch.no_grad()
def evaluate(policy, prompts: list[Prompt], *, env_config: EnvConfig,
             duration: float, settle_window: float, progress: bool = False) -> dict:
    """Fly the learner alone on each prompt (one fleet per prompt, same seeds every call).

    Returns:
        ``{"summary": medians, "per_flight": [...], "one_fragment_rate": ...}``.
    """
    _, per_flight = fly_and_score(
        policy, env_config=dataclasses.replace(env_config, batch_size=len(prompts)),
        schedule=[command_for(p) for p in prompts], duration=duration,
        settle_window=settle_window, progress=progress)
    for p, m in zip(prompts, per_flight):
        m.update(prompt=p.text, klass=p.klass, heldout_template=p.heldout_template)
    summary = summarise_flights(per_flight, prompts)
    summary["by_class"] = {k: summarise_flights(*_where(per_flight, prompts, lambda p: p.klass == k))
                           for k in dict.fromkeys(p.klass for p in prompts)}
    summary["by_template"] = {
        name: summarise_flights(*_where(per_flight, prompts, lambda p: p.heldout_template == held))
        for name, held in TEMPLATE_GROUPS.items()
        if any(p.heldout_template == held for p in prompts)}
    return {"summary": summary, "per_flight": per_flight}


#: The per-template summaries' names: flights of in-training and of held-out templates.
TEMPLATE_GROUPS = {"in_training": False, "held_out": True}
#: A moving flight is misread when its settled heading is further off than this [deg].
MISREAD_DEG = 10.0


def _where(per_flight, prompts, keep):
    pairs = [(m, p) for m, p in zip(per_flight, prompts) if keep(p)]
    return [m for m, _ in pairs], [p for _, p in pairs]


def summarise_flights(per_flight: list[dict], prompts: list[Prompt]) -> dict:
    """Medians over the moving flights, and the measures the demo's targets are stated in:
    the share of moving flights misread (more than :data:`MISREAD_DEG` off), the share in
    one fragment, the median and the highest speed of the stop flights, and 95 % intervals
    of the median heading error and of the misread share (:mod:`compass_rl.evaluation.confidence`)."""
    numeric = [{k: v for k, v in m.items()
                if not isinstance(v, (str, bool)) and k not in ("target_heading", "com_heading_deg")}
               for m in per_flight]
    moving = [m for m, p in zip(numeric, prompts) if p.speed > 0]
    summary = summarise(moving or numeric)
    summary["flights"] = len(numeric)
    summary["one_fragment_rate"] = float(np.mean([m["fragments"] == 1 for m in numeric]))
    if moving:
        summary["misread_rate"] = float(np.mean([m["heading_error_deg"] > MISREAD_DEG
                                                 for m in moving]))
        summary.update(flight_intervals([m["heading_error_deg"] for m in moving], MISREAD_DEG))
    stops = [m for m, p in zip(numeric, prompts) if p.speed == 0]
    if stops:
        summary["stop_mean_speed"] = float(np.median([m["mean_speed"] for m in stops]))
        summary["stop_max_speed"] = float(max(m["mean_speed"] for m in stops))
    return summary

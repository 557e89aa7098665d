"""The reasoning-engine experiment (``experiment=engines``): the paper's engine table and a
cheaper linear-probe view, for every engine available here.

* **COMPASS per engine** (the paper's Table II): COMPASS with the MLP backbone in place of
  MAST, trained by ``recipes/dagger_bc.py`` as the demo trains: one MLP oracle on the true
  command (``engines.oracle``, engine-independent, trained once), then per engine the same
  language-stage overrides and budget from it (``engines.train``; ``{oracle}`` stands for the
  oracle's checkpoint), then flown as individual agents (N = 1) on cardinal test-split
  prompts. Reported: the median settled heading error and its ratio to the first
  engine's, the latency of one reasoning step (one robot), the weights' memory and the
  prefix cache's memory per program.
* **Linear probe**: a ridge head on the last layer's state at each wrapped prompt's last
  token, fitted on cardinal training prompts of the plain class and scored on test-split
  prompts of in-training templates, held-out templates and concepts; plus an ℓ sweep.

Hub engines take part only when already in the local cache; the rest are listed as skipped.
"""

from __future__ import annotations

import dataclasses
import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import torch

from compass_rl.language.corpus import build_corpus
from compass_rl.config import command_for
from compass_rl.evaluation.evaluate import (EvalContext, Section, fly_policy, markdown_table, median,
                                   reference_block, seeded_pick, write_csv)
from compass_rl.io import write_json_atomic
from compass_rl.evaluation.plots import plt, save_figure
from compass_rl.modules.reasoner import _left_pad
from compass_rl.language.engines import engine_config, make_engine

CARDINALS = (0.0, 90.0, 180.0, 270.0)
#: The training recipe the per-engine runs use (a source checkout's ``recipes/``).
RECIPE = Path(__file__).resolve().parents[2] / "recipes" / "dagger_bc.py"


def cardinal_pick(prompts, per_direction: int, seed: int) -> list:
    """``per_direction`` prompts of each cardinal heading (seeded)."""
    out = []
    for h in CARDINALS:
        out += seeded_pick([p for p in prompts if p.heading == h], per_direction, seed)
    return out


def layer_states(engine, prompts, *, suffix: list[int] | None = None,
                 batch: int = 16) -> torch.Tensor:
    """``[L + 1, P, d]`` hidden state of every layer at each wrapped prompt's last token
    (after the token ids ``suffix``, e.g. the recipe's cue, when given)."""
    out = []
    for start in range(0, len(prompts), batch):
        ids = [engine.prompt_ids(p.text) + list(suffix or [])
               for p in prompts[start:start + batch]]
        tokens, mask = _left_pad(ids, max(len(i) for i in ids),
                                 pad=engine.tokenizer.pad_token_id, device=engine.device)
        with torch.no_grad():
            # logits of the last position only: the full vocabulary at every position would
            # cost more than the layers (Gemma: 262k x 640 per token)
            hidden = engine.model(input_ids=tokens, attention_mask=mask, logits_to_keep=1,
                                  output_hidden_states=True).hidden_states
        out.append(torch.stack([h[:, -1].float() for h in hidden]))
    return torch.cat(out, dim=1)


def option_scores(engine, texts: list[str], options: list[str], *,
                  prefix: str = "") -> torch.Tensor:
    """``[P, K]`` log-probability the engine gives each option as its reply to each wrapped
    command (after the token ids of ``prefix``, e.g. "Answer:"): the engine's own answer
    to the wrapper's question, summed over the option's tokens."""
    lead = " " if prefix else ""
    after = engine.tokenizer(prefix, add_special_tokens=False)["input_ids"] if prefix else []
    replies = [engine.tokenizer(lead + o, add_special_tokens=False)["input_ids"] for o in options]
    out = torch.empty(len(texts), len(options))
    for i, text in enumerate(texts):
        base = engine.prompt_ids(text) + after
        ids = [base + r for r in replies]
        # right-aligned, so every row's reply ends at the last position
        tokens, mask = _left_pad(ids, max(map(len, ids)), pad=engine.tokenizer.pad_token_id,
                                 device=engine.device)
        width = max(map(len, replies))
        with torch.no_grad():
            logp = engine.model(input_ids=tokens, attention_mask=mask,
                                logits_to_keep=width + 1).logits.float().log_softmax(-1)
        for k, r in enumerate(replies):
            steps = logp[k, width - len(r):width]  # the positions that predict r's tokens
            out[i, k] = steps.gather(1, torch.tensor(r, device=steps.device)[:, None]).sum()
    return out


def ridge_predict(train_x, y, test_x, ridge: float) -> torch.Tensor:
    """Ridge least squares on standardised states: fitted on ``train_x`` -> ``y`` ``[P, k]``,
    predictions ``[P', k]`` (float64) for ``test_x``."""
    mean, std = train_x.mean(0), train_x.std(0).clamp_min(1e-3)
    a = torch.cat([(train_x - mean) / std, torch.ones(len(train_x), 1)], dim=1).double()
    w = torch.linalg.solve(a.T @ a + ridge * torch.eye(a.shape[1], dtype=torch.float64),
                           a.T @ y.double())
    return torch.cat([(test_x - mean) / std, torch.ones(len(test_x), 1)], dim=1).double() @ w


def bearing_head_error(train_x, train_h, test_x, test_h, ridge: float = 1e-2) -> np.ndarray:
    """Fit a linear head z -> (cos θ, sin θ) on train (ridge least squares on standardised
    z) and return the test errors [deg]."""
    rad = torch.tensor(np.radians(train_h), dtype=torch.float64)
    pred = ridge_predict(train_x, torch.stack([rad.cos(), rad.sin()], dim=1), test_x, ridge)
    heading = np.degrees(np.arctan2(pred[:, 1].numpy(), pred[:, 0].numpy()))
    return np.abs(np.mod(heading - np.asarray(test_h) + 180.0, 360.0) - 180.0)


def number_line_error(train_x, train_h, test_x, test_h, ridge: float = 1e-2) -> np.ndarray:
    """Fit a linear head z -> θ itself (the bearing as a number, no wrap) and return the
    test errors [deg]: whether the state carries a bearing written in digits linearly."""
    y = torch.tensor(np.asarray(train_h, dtype=np.float64))[:, None]
    return np.abs(ridge_predict(train_x, y, test_x, ridge)[:, 0].numpy() - np.asarray(test_h))


def probe_sets(corpus, s: dict, seed: int) -> tuple[list, dict[str, list]]:
    """The probe's training prompts and its three test sets (cardinal headings only)."""
    cardinal = [p for p in corpus.select(split="train", klass="plain") if p.heading in CARDINALS]
    test = [p for p in corpus.select(split="test", klass="plain") if p.heading in CARDINALS]
    concept = [p for p in corpus.select(split="test", klass="vague") if p.heading in CARDINALS]
    k = s["test_prompts"] // len(CARDINALS)
    return cardinal_pick(cardinal, s["train_prompts"] // len(CARDINALS), seed), {
        "in-training templates": cardinal_pick([p for p in test if not p.heldout_template], k, seed),
        "held-out templates": cardinal_pick([p for p in test if p.heldout_template], k, seed),
        "concept": cardinal_pick(concept, k, seed)}


def probe(engine, train, tests: dict[str, list], sweep: bool) -> tuple[dict, list | None]:
    """Median probe errors per test set, and the ℓ sweep on the concept set."""
    headings = [p.heading for p in train]
    states = layer_states(engine, train)
    row, curve = {}, None
    for name, prompts in tests.items():
        test_states = layer_states(engine, prompts)
        truth = [p.heading for p in prompts]
        row[name] = float(np.median(bearing_head_error(states[-1], headings, test_states[-1],
                                                        truth)))
        if sweep and name == "concept":
            curve = [(layer, float(np.median(bearing_head_error(
                states[layer], headings, test_states[layer], truth))))
                for layer in range(1, states.shape[0])]
    return row, curve


#: What a run under ``runs/`` was trained with (engine, seed, recipe overrides): a run is
#: reused or resumed only under the same settings.
RUN_SETTINGS = "engine_run.json"


def _check_same_settings(run: Path, settings: dict, *, given_key: str) -> None:
    """Refuse a run folder trained (or started) under other settings than ``settings``."""
    path = run / RUN_SETTINGS
    recorded = json.loads(path.read_text()) if path.is_file() else None
    if recorded == settings:
        return
    if recorded is None:
        why = f"it has no {RUN_SETTINGS} saying what it was trained with"
    else:
        changed = sorted(k for k in settings if recorded.get(k) != settings[k])
        why = f"it was trained with other {', '.join(changed)} ({path})"
    raise ValueError(f"{run} cannot be reused: {why}; remove it or choose another out_dir to "
                     f"train it again, or pass engines.checkpoints.{given_key}="
                     f"{run / 'checkpoints' / 'last.pt'} to fly it as it is")


def train_compass(ctx: EvalContext, name: str | None, folder: Path, overrides: list[str],
                  oracle: Path | None = None) -> Path:
    """The checkpoint of engine ``name`` (None: the shared oracle): given in
    ``engines.checkpoints``, or trained by the recipe into ``folder / name`` (a finished run
    is reused, a killed one resumed); ``{folder}`` and ``{oracle}`` in an override stand for
    ``folder`` and the oracle's checkpoint. Raises RuntimeError with the run's last line when
    training fails."""
    given = (ctx.settings.get("checkpoints") or {}).get(name or "oracle")
    if given:
        return Path(given)
    run = folder / (name or "oracle")
    ckpt = run / "checkpoints" / "last.pt"
    settings = {"engine": name, "seed": ctx.seed, "overrides": list(overrides)}
    if run.exists():
        _check_same_settings(run, settings, given_key=name or "oracle")
    if (run / "metrics.json").is_file() and ckpt.is_file():
        return ckpt
    if not RECIPE.is_file():
        raise ValueError(f"{RECIPE} is missing (an installed package without recipes/): pass "
                         f"engines.checkpoints.{name}=<checkpoint> instead")
    args = [sys.executable, str(RECIPE), *([f"engine={name}"] if name else []),
            f"out_dir={run}", f"seed={ctx.seed}", "progress=false",
            *(o.replace("{folder}", str(folder)).replace("{oracle}", str(oracle))
              for o in overrides)]
    if run.exists():
        args.append("resume=true")
    run.mkdir(parents=True, exist_ok=True)
    write_json_atomic(run / RUN_SETTINGS, settings)
    proc = subprocess.run(args, capture_output=True, text=True)
    log = folder / f"{run.name}.log"
    log.write_text(proc.stderr)
    if proc.returncode or not ckpt.is_file():
        last = (proc.stderr.strip().splitlines() or ["no output"])[-1]
        raise RuntimeError(f"training {run.name} failed ({log}): {last}")
    return ckpt


def step_latency(policy, repeats: int = 20) -> float:
    """Median seconds of one reasoning step of one robot (the two loop tokens)."""
    reasoner = policy.reasoner
    f = policy.feedback.rest[None]  # f at rest, as at the first reasoning step
    index = torch.zeros(1, dtype=torch.long)
    times = []
    with torch.no_grad():
        for i in range(repeats + 3):
            t0 = time.perf_counter()
            reasoner.step(f, index)
            if i >= 3:
                times.append(time.perf_counter() - t0)
    return float(np.median(times))


def fly_engine(ctx: EvalContext, checkpoint: Path, prompts: list) -> dict:
    """Fly ``checkpoint`` as individual agents on ``prompts``: errors, latency, memory."""
    s = ctx.settings
    schedules = [command_for(p) for p in prompts]
    _, metrics, policy = fly_policy(ctx, "compass", schedules, n_agents=1,
                                    duration=s["duration"], settle=s["settle"],
                                    commands=[sc.commands[0] for sc in schedules],
                                    checkpoint=str(checkpoint))
    engine = policy.reasoner.engine
    plan = policy.reasoner.cache.plan
    return {"flights": len(prompts),
            "median_error_deg": median(m["heading_error_deg"] for m in metrics),
            "latency_ms": step_latency(policy) * 1e3,
            "weights_gb": sum(t.numel() * t.element_size() for t in engine.model.parameters()) / 1e9,
            "cache_mb_per_program": plan.slot_bytes / 1e6,
            "dtype": engine.precision}


def engines(ctx: EvalContext) -> Section:
    """COMPASS-MLP per engine at N = 1 (the paper's engine table) and the linear probe."""
    s = ctx.settings
    out = ctx.folder("engines")
    corpus = build_corpus(0)
    train, tests = probe_sets(corpus, s, ctx.seed)
    flights = cardinal_pick(corpus.select(split="test", klass="plain"), s["per_direction"],
                            ctx.seed)
    rows, skipped, sweep = [], [], None
    oracle = train_compass(ctx, None, out / "runs", list(s["oracle"]))
    for name in s["engines"]:
        config = engine_config(name)
        overrides = list(s["train"])
        if config.kind == "pretrained":  # never download here: use what is cached
            config = dataclasses.replace(config, local_files_only=True)
            overrides.append("engine.local_files_only=true")
        try:
            engine = make_engine(config)
        except (OSError, FileNotFoundError, ValueError) as err:
            skipped.append(f"{name} ({str(err).splitlines()[0][:120]})")
            continue
        t0 = time.perf_counter()
        errors, curve = probe(engine, train, tests, sweep=name == s["sweep_engine"])
        row = {"engine": name, "ell": engine.ell, "d_lm": engine.hidden_size,
               **{f"probe_{k}": v for k, v in errors.items()},
               "probe_s_per_prompt": (time.perf_counter() - t0)
               / (len(train) + sum(map(len, tests.values())))}
        sweep = curve or sweep
        del engine
        try:
            checkpoint = train_compass(ctx, name, out / "runs", overrides, oracle=oracle)
            row.update(fly_engine(ctx, checkpoint, flights))
        except (RuntimeError, ValueError) as err:
            skipped.append(f"{name}, COMPASS ({str(err)[:160]})")
        rows.append(row)
    _relative(rows, "median_error_deg", "error_vs_ref")
    _relative(rows, "probe_concept", "probe_concept_vs_ref")
    write_csv(out / "engines.csv", rows)
    if sweep:
        write_csv(out / "ell_sweep.csv", [{"ell": a, "median_error_deg": b} for a, b in sweep])
    _figure(rows, sweep, s["sweep_engine"], out / "engines.png")
    return Section("engines", "Reasoning engines", _body(ctx, rows, skipped, train, tests,
                                                         flights))


def _relative(rows: list[dict], key: str, to: str) -> None:
    ref = next((r.get(key) for r in rows if r.get(key) is not None), None)
    for r in rows:
        r[to] = r[key] / ref if ref and r.get(key) is not None else None


def _figure(rows, sweep, sweep_engine, path) -> None:
    fig, (ax, ax_s) = plt.subplots(1, 2, figsize=(10, 3.8), constrained_layout=True)
    flown = [r for r in rows if r.get("median_error_deg") is not None]
    ax.bar([r["engine"] for r in flown], [r["median_error_deg"] for r in flown])
    ax.set_ylabel("COMPASS-MLP, N = 1: median error [deg]")
    if sweep:
        ax_s.plot(*zip(*sweep), "o-")
        ax_s.set_title(f"probe ℓ sweep (concepts): {sweep_engine}")
    ax_s.set_xlabel("ℓ (layer read)")
    ax_s.set_ylabel("median probe error [deg]")
    save_figure(fig, path)


def _body(ctx, rows, skipped, train, tests, flights) -> str:
    s = ctx.settings
    get = lambda r, k: r.get(k)  # noqa: E731 - a missing cell prints as "-"
    compass = markdown_table(
        ["engine", "ℓ", "d_LM", "flights", "median error [deg]", "err. (v. ref)",
         "latency / reasoning step", "weights", "prefix cache / program", "dtype"],
        [[r["engine"], r["ell"], r["d_lm"], get(r, "flights"), get(r, "median_error_deg"),
          get(r, "error_vs_ref"),
          None if get(r, "latency_ms") is None else f"{r['latency_ms']:.0f} ms",
          None if get(r, "weights_gb") is None else f"{r['weights_gb']:.2f} GB",
          None if get(r, "cache_mb_per_program") is None else f"{r['cache_mb_per_program']:.1f} MB",
          get(r, "dtype")] for r in rows])
    names = list(tests)
    probe_table = markdown_table(
        ["engine", *(f"{n} [deg]" for n in names), "concept (v. ref)", "forward / prompt"],
        [[r["engine"], *(r[f"probe_{n}"] for n in names), r["probe_concept_vs_ref"],
          f"{r['probe_s_per_prompt'] * 1e3:.0f} ms"] for r in rows])
    skipped_line = ("Not run: " + "; ".join(skipped) + ".\n\n") if skipped else ""
    return (f"COMPASS with the MLP backbone in place of MAST: an MLP oracle on the true "
            f"command ({' '.join(s['oracle'])}), then per engine by `recipes/dagger_bc.py` with "
            f"the same settings ({' '.join(s['train'])}), flown "
            f"as individual agents (N = 1) on {len(flights)} cardinal test-split prompts of "
            f"the plain class, {s['duration']:g} s, settled over the last {s['settle']:g} s; "
            f"the reference is the first engine. Latency: one reasoning step of one robot; "
            f"memory: the LM's weights and one program's stored keys and values; on "
            f"{ctx.hardware}.\n\n{compass}\n\n"
            f"Linear probe (ridge) on the last layer's state at each wrapped prompt's last "
            f"token, fitted on {len(train)} cardinal training prompts of the plain class, "
            f"scored on test-split prompts ({', '.join(f'{n}: {len(p)}' for n, p in tests.items())}).\n\n"
            f"{probe_table}\n\n![engines](engines/engines.png)\n\n"
            + skipped_line + reference_block("engines"))

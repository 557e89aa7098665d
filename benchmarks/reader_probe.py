"""How well the reader variant's language layer reads unseen commands, before any flight.

    python benchmarks/reader_probe.py --engine gemma3-270m --steps 600
    python benchmarks/reader_probe.py --vary numeric --per-class 192 960 --steps 600
    python benchmarks/reader_probe.py --per-class 192 960 --set model.reader.hidden=1024
    python benchmarks/reader_probe.py --per-class 192 --steps 3000 --curve 250
    python benchmarks/reader_probe.py --cues "The fleet should fly" "The fleet should fly|So"
    python benchmarks/reader_probe.py --per-class 192 --fit-seeds 0 1 2

The demo's reader stage starts by fitting the goal token g and the 16-anchor command reader
to the commanded velocity of every training program, z at f = rest (``pretrain_reader``),
and its misread flights are mostly commands this read-out gets wrong. This probe runs that
pretraining alone, on the recipe's training draw (its classes, prompts per class, corpus
seed, seed, cue and reader settings, read from its config, with ``--set`` overrides), once
per ``--per-class`` size of the ``--vary`` class (the other classes keep the recipe's draw),
and then reads the demo's test prompts (``--test-per-class`` per class, never trained on)
with the fitted g and reader. Each run starts from the same weights and sees the same steps,
and prints its row when it ends. Cells are the median heading error of the reader's
estimate / the share of moving prompts read more than 10° off (the demo's "misread");
Hold: the fastest estimated stop speed. Baseline: the first size. The last line is
``reader_probe_misread_<class>_<size>_vs_<first>=<ratio>``: the varied class's misread
share on its test prompts at the last size against the first. ``--curve K`` also reads
every prompt set every K steps (rows ``step K``): how the read-out of unseen commands moves
as the fit goes on. A second table splits the varied class's moving test prompts by
template (trained, then held-out), one column per run; ``--list-misread`` lists each run's
misread test prompts with the heading read. ``--cues`` runs once per entry instead, the
programs ending with each of its '|'-separated cues in turn (``traces.cue`` as a list): a
prompt is then read as the mean of its programs' estimates, what a fleet whose robots read
the cues in turn flies about, and a line after the row reads each cue alone; the last line
is then ``reader_probe_misread_all_<W>cues_vs_<first>cues=<ratio>`` over all moving prompts.
``--fit-seeds`` repeats every run once per seed of the fit (g's and the reader's initial
weights and the batch order; the prompt draws keep the recipe's seed): a line per draw gives
each seed's share of all moving prompts misread, their range and how many prompts every fit
and some fit misread, then a row reads each test prompt as the mean of the fits' estimates
(robots carrying one fit each). The last two lines are then how far one fit of the same
settings lies from another, ``reader_probe_misread_all_max_vs_min_over_<k>_fit_seeds=<ratio>``,
and the mean reading against the first seed's fit alone (of the last draw),
``reader_probe_misread_all_mean_of_<k>_fits_vs_fit_seed_<first>=<ratio>``.
"""

from __future__ import annotations

import argparse
import dataclasses
import tempfile
import time
from collections.abc import Mapping

import numpy as np
import torch
from omegaconf import DictConfig, ListConfig, OmegaConf

from compass_rl.language.corpus import CLASS_SPECS, build_corpus
from compass_rl.language.engines import engine_config, make_engine
from compass_rl.envs.dynamics import OBS_DIM
from compass_rl.evaluation.evaluate import MISREAD_DEG, seeded_pick
from compass_rl.language.headings import CRUISE_SPEED, heading_error, velocity_to_heading
from compass_rl.precision import cpu_flags, dtype_name, keep_freed_memory, peak_rss_gb
from compass_rl.language.traces import SamplingConfig, TraceStore
from compass_rl.training.aids import calibrate_reasoner, pretrain_reader, reader_fit_loss
from compass_rl.language.draws import draw_prompts
from compass_rl.policies import PolicySpec, build_policy, cue_texts, load_programs
from language_probe import recipe_config  # the recipe's settings (a sibling script)
from compass_rl.config import FeedbackConfig, GoalConfig, ModelConfig, ReaderConfig
from compass_rl.modules.registry import backbone_config


@torch.no_grad()
def estimates(policy, prompts, variant: int | None = None) -> torch.Tensor:
    """The reader's estimate [v_east/5, v_north/5, s/5] of each prompt, f = rest: its program
    ``variant`` (mod its count), or with ``None`` the mean of the estimates over all its
    programs (one per trace and cue; a fleet's robots read them in turn)."""
    count = policy.programs.count
    pairs = [(i, int(policy.programs.table[p.index, r]))
             for i, p in enumerate(prompts)
             for r in (range(int(count[p.index])) if variant is None
                       else [variant % int(count[p.index])])]
    owner, rows = (torch.tensor(c) for c in zip(*pairs))
    est = torch.cat([policy.reader(policy.z_at_rest(chunk)) for chunk in rows.split(64)])
    return torch.zeros(len(prompts), est.shape[-1]).index_add_(0, owner, est) / torch.bincount(
        owner, minlength=len(prompts)).unsqueeze(-1)


def read_commands(est: torch.Tensor) -> tuple[np.ndarray, np.ndarray]:
    """Heading [deg] and speed [m/s] of each estimate."""
    return velocity_to_heading(est[:, :2]).numpy(), (est[:, 2] * CRUISE_SPEED).numpy()


def score(policy, prompts, variant: int | None = None) -> dict[str, tuple[str, float | None]]:
    """``{class: (cell, misread share)}`` and ``"all"`` (the moving classes together): the
    median error / misread share; Hold: the fastest estimated stop speed (no share)."""
    return score_estimates(estimates(policy, prompts, variant), prompts)


def score_estimates(est: torch.Tensor, prompts) -> dict[str, tuple[str, float | None]]:
    """:func:`score` of given estimates, one row per prompt."""
    heading, speed = read_commands(est)
    cells, errors = {}, []
    for klass in dict.fromkeys(p.klass for p in prompts):
        pick = [i for i, p in enumerate(prompts) if p.klass == klass]
        if prompts[pick[0]].heading is None:
            cells[klass] = (f"{speed[pick].max():.2f} m/s", None)
            continue
        err = heading_error(heading[pick], np.array([prompts[i].heading for i in pick]))
        errors.append(err)
        cells[klass] = _cell(err)
    cells["all"] = _cell(np.concatenate(errors)) if errors else (cells[klass][0], None)
    return cells


def _cell(err: np.ndarray) -> tuple[str, float]:
    misread = float((err > MISREAD_DEG).mean())
    return f"{np.median(err):.1f}° / {misread:.0%}", misread


def probe(engine, recipe, train, test, extra, args, scratch, cues, fit_seed: int) -> dict:
    """One pretraining from fresh weights on ``train`` (initial g and reader and batch order
    from ``fit_seed``); then the test prompts, ``extra`` test prompts of the varied class
    (split by template) and a draw of its training prompts, read with what it learnt."""
    store = TraceStore(f"{scratch}/traces", engine=engine.identity)
    sampling = SamplingConfig(**OmegaConf.to_container(recipe.traces.sampling))
    # a scratch store: traces (where sampled) fill each call from several prompts
    programs, rows, _ = load_programs(engine, store, train + test + extra, k=1, sampling=sampling,
                                      seed=recipe.traces.seed, rose=recipe.traces.rose,
                                      cue=cues, mix_prompts=True, progress=True)
    m = recipe.model
    torch.manual_seed(fit_seed)
    policy = build_policy(
        PolicySpec(
            stage="language",
            backbone=backbone_config("mast"),
            model=ModelConfig(
                context="command",
                goal=GoalConfig(**m.goal),
                feedback=FeedbackConfig(**m.feedback),
                reader=ReaderConfig(**m.reader),
            ),
            seed=fit_seed,
        ),
        obs_dim=OBS_DIM,
        engine=engine,
        programs=programs,
        rows=rows,
        prefix_cache_gb=args.cache_gb,
    )
    calibrate_reasoner(policy, train)  # z statistics from the training programs, as the recipe
    fitted = seeded_pick([p for p in train if p.klass == args.vary], len(extra), recipe.seed)
    split = {name: [p for p in extra if p.heldout_template == held]
             for name, held in (("in", False), ("held", True))}

    variants = int(policy.programs.count.max())

    def read_all() -> dict:
        est = estimates(policy, test)
        return {"test": score_estimates(est, test), "estimates": est,
                "train": score(policy, fitted)["all"][0],
                **{name: score(policy, ps)["all"][0] if ps else "-"
                   for name, ps in split.items()},
                "variants": [score(policy, test, v)["all"][0] for v in range(variants)]
                if variants > 1 else []}

    def by_template() -> dict[tuple[str, bool], str]:
        varied = [p for p in test + extra if p.klass == args.vary and p.heading is not None]
        groups: dict[tuple[str, bool], list] = {}
        for p in varied:
            groups.setdefault((template_of(p), p.heldout_template), []).append(p)
        return {key: f"{score(policy, ps)['all'][0]} ({len(ps)})"
                for key, ps in sorted(groups.items(), key=lambda kv: (kv[0][1], kv[0][0]))}

    def curve_point(step: int) -> None:
        if args.curve and step % args.curve == 0 and step < args.steps:
            r = read_all()
            print(row(f"step {step}", r), flush=True)
            if r["variants"]:
                print(variant_line(r), flush=True)

    t0 = time.perf_counter()
    losses = pretrain_reader(policy, train, steps=args.steps, lr=recipe.pretrain.lr,
                             weight_decay=recipe.train.weight_decay,
                             kl_weight=recipe.loss.reader_kl_weight,
                             seed=fit_seed, progress=True, on_step=curve_point)
    seconds = time.perf_counter() - t0
    return {**read_all(), "templates": by_template(), "misread": misread(policy, test),
            "loss": (losses[0], reader_fit_loss(losses)), "seconds": seconds}


def misread(policy, prompts) -> list[str]:
    """One table row per moving prompt read more than 10° off: class, text, held-out
    template, commanded and read heading."""
    moving = [p for p in prompts if p.heading is not None]
    heading, _ = read_commands(estimates(policy, moving))
    err = heading_error(heading, np.array([p.heading for p in moving]))
    return [f"| {p.klass} | {p.text} | {'yes' if p.heldout_template else 'no'} | "
            f"{p.heading:.1f}° | {h:.1f}° |"
            for p, h, e in zip(moving, heading, err) if e > MISREAD_DEG]


def variant_line(r: dict) -> str:
    """All moving test prompts read by each program variant alone (one per trace and cue),
    where a prompt has several; the row's "all moving" cell is their mean estimate."""
    if not r["variants"]:
        return ""
    return ("all moving, one program each: "
            + ", ".join(f"#{v} {cell}" for v, cell in enumerate(r["variants"])))


def template_of(prompt) -> str:
    """The template a prompt was written from (its surface as ``{s}``)."""
    return prompt.text.replace(prompt.surface, "{s}", 1)


def template_table(vary: str, results: dict) -> list[str]:
    """The varied class's moving test prompts by template, one column per run: median error
    / misread share (prompts), held-out templates last."""
    sizes = list(results)
    keys = list(results[sizes[0]]["templates"])
    lines = [f"| {vary} template | held out | " + " | ".join(f"{n} prompts" for n in sizes)
             + " |", "|---|---|" + "---|" * len(sizes)]
    for template, held in keys:
        lines.append(f"| {template} | {'yes' if held else 'no'} | "
                     + " | ".join(results[n]["templates"].get((template, held), "-")
                                  for n in sizes) + " |")
    return lines


def row(label, r: dict) -> str:
    """One table row: the test cells per class, all moving, the varied class's template
    split and training prompts, then the loss and wall time where ``r`` has them."""
    cells = [label, *(cell for klass, (cell, _) in r["test"].items() if klass != "all"),
             r["test"]["all"][0], r["in"], r["held"], r["train"]]
    if "loss" in r:
        cells += [f"{r['loss'][0]:.3f} → {r['loss'][1]:.3f}", f"{r['seconds']:.0f} s"]
    else:
        cells += ["", ""]
    return "| " + " | ".join(cells) + " |"


def seed_spread(results: dict, runs: dict, test) -> tuple[list[str], float]:
    """Per training draw and cue set: each fit seed's share of all moving test prompts
    misread and their range; how many prompts every fit and some fit misread; and a row
    reading each prompt as the mean of the fits' estimates (robots carrying one fit each,
    a fleet flying about the mean of their readings). Also the mean reading's misread
    share of the last group."""
    groups: dict[tuple, list[str]] = {}
    for label, (n, cues, _) in runs.items():
        groups.setdefault((n, len(cues)), []).append(label)
    moving = np.array([p.heading is not None for p in test])
    commanded = np.array([p.heading if p.heading is not None else 0.0 for p in test])
    lines, mean_share = [], float("nan")
    for (n, c), labels in groups.items():
        draw = f"{n} prompts{f', {c} cues' if c > 1 else ''}"
        shares = [results[k]["test"]["all"][1] for k in labels]
        wrong = np.stack([heading_error(read_commands(results[k]["estimates"])[0], commanded)
                          > MISREAD_DEG for k in labels])[:, moving]
        mean = score_estimates(torch.stack([results[k]["estimates"] for k in labels]).mean(0),
                               test)
        mean_share = mean["all"][1]
        lines += [f"all moving misread over fit seeds, {draw}: "
                  + ", ".join(f"{v:.0%}" for v in shares)
                  + f" (range {100 * (max(shares) - min(shares)):.0f} points); misread by every "
                  f"fit {int(wrong.all(0).sum())}, by some fit {int(wrong.any(0).sum())} of "
                  f"{int(moving.sum())}",
                  row(f"{draw}, mean of {len(labels)} fits",
                      {"test": mean, "in": "-", "held": "-", "train": "-"})]
    return lines, mean_share


def with_overrides(recipe, items: list[str]):
    """``recipe`` with ``KEY=VALUE`` overrides of keys it has, each keeping its key's type."""
    for item in items:
        key, sep, value = item.partition("=")
        old = OmegaConf.select(recipe, key, default=KeyError)
        if not sep or old is KeyError or isinstance(old, (dict, list, DictConfig, ListConfig)):
            raise SystemExit(f"--set {item}: give KEY=VALUE with KEY a setting of the training "
                             "recipe's config (e.g. model.reader.hidden=1024)")
        try:
            new = value if old is None or isinstance(old, str) else (
                value.lower() in ("1", "true") if isinstance(old, bool) else type(old)(value))
        except ValueError:
            raise SystemExit(f"--set {item}: {key} must be of type {type(old).__name__}, "
                             f"not {value!r}") from None
        OmegaConf.update(recipe, key, new)
    return recipe


def print_header(args, recipe, engine, n_test: int, baseline: int) -> None:
    """The run's settings, then the head of the results table."""
    print(f"engine {args.engine} ({dtype_name(engine.dtype)}, ell = {engine.ell}), "
          f"{args.steps} pretraining steps of 64 programs, {n_test} test prompts, "
          f"{torch.get_num_threads()} threads, "
          f"CPU {cpu_flags()}; reader hidden {recipe.model.reader.hidden}, anchors "
          f"{recipe.model.reader.anchors}, goal tokens {recipe.model.goal.tokens}"
          f"{f' (g from {recipe.model.goal.init!r})' if recipe.model.goal.init else ''}, lr "
          f"{recipe.pretrain.lr} (constant)"
          f"{' (' + ' '.join(args.set) + ')' if args.set else ''}; baseline: {baseline} "
          f"{args.vary} prompts")
    print(f"| {args.vary} prompts | " + " | ".join(recipe.data.classes)
          + f" | all moving | {args.vary} test, in-training templates | {args.vary} test, "
          f"held-out templates | {args.vary} "
          "training prompts | loss first → last 50 | pretraining |")
    print("|---|" + "---|" * (len(recipe.data.classes) + 6), flush=True)


def print_summary(args, results: dict, runs: dict, test, sizes: list[int], n_cue_sets: int,
                  n_seeds: int) -> None:
    """After every run: the template table, the misread lists, peak RSS and the last line."""
    print("\n" + "\n".join(template_table(args.vary, results)))
    if args.list_misread:
        for label, r in results.items():
            print(f"\nmisread test prompts, {label} {args.vary} prompts "
                  f"({len(r['misread'])})\n| class | prompt | held-out template | commanded | "
                  "read |\n|---|---|---|---|---|")
            print("\n".join(r["misread"]))
    print(f"peak RSS {peak_rss_gb():.1f} GB")
    labels = list(results)
    if n_seeds > 1:
        lines, mean = seed_spread(results, runs, test)
        print("\n".join(lines))
        shares = [results[k]["test"]["all"][1] for k in labels]
        print(f"reader_probe_misread_all_max_vs_min_over_{n_seeds}_fit_seeds="
              f"{max(shares) / min(shares) if min(shares) else float('nan'):.2f}")
        first = results[labels[-n_seeds]]["test"]["all"][1]
        print(f"reader_probe_misread_all_mean_of_{n_seeds}_fits_vs_fit_seed_"
              f"{runs[labels[-n_seeds]][2]}={mean / first if first else float('nan'):.2f}")
        return
    if n_cue_sets > 1:
        first, last = (results[k]["test"]["all"][1] for k in (labels[0], labels[-1]))
        print(f"reader_probe_misread_all_{len(runs[labels[-1]][1])}cues_vs_"
              f"{len(runs[labels[0]][1])}cues="
              f"{last / first if first else float('nan'):.2f}")
        return
    first, last = (results[k]["test"][args.vary][1] for k in (labels[0], labels[-1]))
    print(f"reader_probe_misread_{args.vary}_{sizes[-1]}_vs_{sizes[0]}="
          f"{last / first if first else float('nan'):.2f}")


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--engine", default="gemma3-270m", help="the demo's engine by default")
    parser.add_argument("--vary", default="numeric", choices=sorted(CLASS_SPECS))
    parser.add_argument("--per-class", type=int, nargs="+", default=None,
                        help="training prompts of the --vary class, one run each (default: "
                             "the recipe's, then 5x)")
    parser.add_argument("--steps", type=int, default=None,
                        help="pretraining steps (default: the recipe's reader_pretrain_steps)")
    parser.add_argument("--test-per-class", type=int, default=16, help="the demo's test flights")
    parser.add_argument("--diagnostic", type=int, default=128,
                        help="test prompts of the --vary class drawn for its template split")
    parser.add_argument("--cache-gb", type=float, default=None,
                        help="prefix-cache budget [GB] (default: every program stored)")
    parser.add_argument("--dtype", default=None,
                        help="engine dtype (default: the engine config's, auto: what the "
                             "recipe's stages run in on this machine)")
    parser.add_argument("--ell", type=int, default=None,
                        help="extraction depth: z after the first ell layers (default: the "
                             "engine config's)")
    parser.add_argument("--curve", type=int, default=0, metavar="K",
                        help="also read the test prompts every K pretraining steps (a row "
                             "per point, labelled 'step K'; 0: only at the end)")
    parser.add_argument("--list-misread", action="store_true",
                        help="also list each run's moving test prompts read more than 10° off")
    parser.add_argument("--cues", nargs="+", default=None, metavar="CUE[|CUE...]",
                        help="one run per entry, its programs ending with each of the "
                             "'|'-separated cues in turn (default: the recipe's traces.cue)")
    parser.add_argument("--fit-seeds", type=int, nargs="+", default=None, metavar="SEED",
                        help="one run per seed of the fit (g's and the reader's initial "
                             "weights, the batch order), the prompt draws unchanged "
                             "(default: the recipe's seed)")
    parser.add_argument("--set", nargs="+", default=[], metavar="KEY=VALUE",
                        help="recipe overrides, e.g. model.reader.hidden=1024")
    args = parser.parse_args(argv)
    keep_freed_memory()
    recipe = with_overrides(recipe_config(), args.set)
    base = recipe.data.prompts_per_class  # one count, or one per class
    varied = base[args.vary] if isinstance(base, Mapping) else base
    sizes = args.per_class or [varied, 5 * varied]
    args.steps = recipe.pretrain.steps if args.steps is None else args.steps
    if args.steps < 1 or min(sizes) < 1 or args.test_per_class < 1 or args.curve < 0:
        raise SystemExit("--steps, --per-class and --test-per-class must be >= 1, --curve >= 0")
    if args.fit_seeds and len(set(args.fit_seeds)) < len(args.fit_seeds):
        raise SystemExit(f"--fit-seeds {' '.join(map(str, args.fit_seeds))}: give each seed once")
    classes = list(recipe.data.classes)
    if args.vary not in classes:
        raise SystemExit(f"--vary {args.vary} is not a training class: choose one of {classes}")
    corpus = build_corpus(recipe.data.corpus_seed)
    config = engine_config(args.engine)
    engine = make_engine(dataclasses.replace(config, dtype=args.dtype or config.dtype,
                                             ell=config.ell if args.ell is None else args.ell))

    def draw(split, klasses, n):
        return draw_prompts(corpus, classes=klasses, split=split, per_class=n, seed=recipe.seed)

    test = draw("test", classes, args.test_per_class)
    others = draw("train", [c for c in classes if c != args.vary], base)
    extra = [p for p in draw("test", [args.vary], args.diagnostic) if p not in test]
    print_header(args, recipe, engine, len(test), sizes[0])
    cue_sets = ([c.split("|") for c in args.cues] if args.cues
                else [cue_texts(recipe.traces.cue)])
    seeds = args.fit_seeds or [recipe.seed]
    runs = {(f"{n}" + ("" if len(cue_sets) == 1 else f", {len(c)} cue{'s' * (len(c) > 1)}")
             + ("" if len(seeds) == 1 else f", fit seed {s}")): (n, c, s)
            for n in sizes for c in cue_sets for s in seeds}
    results = {}
    with tempfile.TemporaryDirectory() as scratch:
        # each row as its run ends: a stop keeps the rest
        for label, (n, cues, seed) in runs.items():
            train = others + draw("train", [args.vary], n)
            r = results[label] = probe(engine, recipe, train, test, extra, args, scratch, cues,
                                       fit_seed=seed)
            print(row(label, r), flush=True)
            if r["variants"]:
                print(variant_line(r), flush=True)
    print_summary(args, results, runs, test, sizes, n_cue_sets=len(cue_sets), n_seeds=len(seeds))


if __name__ == "__main__":
    main()

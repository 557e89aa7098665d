"""How well an engine's hidden state reads the heading of unseen commands: a linear probe.

    python benchmarks/language_probe.py --engine smollm2
    python benchmarks/language_probe.py --engine gemma3-270m --ridge 10 100

The prompts are the demo's: the training prompts of ``recipes/dagger_bc.py`` (its classes,
prompts per class, corpus seed and seed, read from its config) and ``--test-per-class``
test prompts of each class, each wrapped as the recipe wraps it and followed by its cue.
For every layer ℓ a ridge head on the standardised state at the program's last token is
fitted to (cos θ, sin θ) of the moving training prompts and scored on the moving test
prompts: the median heading error and the share read more than 10° off (the demo's
"misread"), then that share per class at the best layer and at the last (same ridge), and
for the Numeric prompts a ridge head to the bearing as a number (degrees, no wrap).
Baseline: the same probe on the last layer. The last line is ``probe_best_misread=<share>``
(best layer).

``--answer "Answer:"`` asks the engine itself instead: for each test prompt, the wrapper's
option it scores most likely as its reply (after the given prefix), raw and calibrated
(each option's score less its score for a command with no content, "N/A"), with the share
of moving prompts answered more than 10° off per class, how often Hold is answered Stop and
what it answers. Its last line is ``probe_answer_misread=<share>`` (calibrated).
"""

from __future__ import annotations

import argparse
import dataclasses
import time
from collections import Counter
from pathlib import Path

import numpy as np
import torch
from hydra import compose, initialize_config_dir

from compass_rl.language.corpus import ROSE8, ROSE8_HEADINGS, build_corpus
from compass_rl.evaluation.engine_table import (bearing_head_error, layer_states, number_line_error,
                                     option_scores)
from compass_rl.language.engines import engine_config, make_engine
from compass_rl.evaluation.evaluate import MISREAD_DEG
from compass_rl.evaluation.metrics import heading_error_deg
from compass_rl.precision import cpu_flags
from compass_rl.language.draws import draw_prompts

#: The training recipe's config folder.
CONFIG_DIR = Path(__file__).resolve().parents[1] / "recipes" / "config"


def recipe_config(overrides=("preset=reader",)):
    """The training recipe's composed config (default: its reader stage, whose programs and
    reader the probes read)."""
    with initialize_config_dir(config_dir=str(CONFIG_DIR), version_base="1.3"):
        return compose(config_name="dagger_bc", overrides=list(overrides))


def per_class_table(train_x, train, test_x, test, *, layer: int, ridge: float) -> None:
    """The misread share per class at ``layer`` and at the last layer (same ridge)."""
    last = train_x.shape[0] - 1
    train_h, test_h = [p.heading for p in train], [p.heading for p in test]
    at = {k: bearing_head_error(train_x[k], train_h, test_x[k], test_h, ridge=ridge)
          for k in (layer, last)}
    print(f"| class | read > 10° off at layer {layer} | at layer {last} |")
    print("|---|---|---|")
    for klass in dict.fromkeys(p.klass for p in test):
        pick = np.array([p.klass == klass for p in test])
        print(f"| {klass} | " + " | ".join(f"{(at[k][pick] > MISREAD_DEG).mean():.0%}"
                                          for k in (layer, last)) + " |")


def number_line(train_x, train, test_x, test, *, ridges: list[float]) -> None:
    """Numeric prompts alone: a ridge head to the bearing as a number (degrees, no wrap),
    its best layer and the last."""
    pick = [np.array([p.klass == "numeric" for p in ps]) for ps in (train, test)]
    if not (pick[0].any() and pick[1].any()):
        return
    train_h, test_h = ([p.heading for p, keep in zip(ps, m) if keep]
                       for ps, m in zip((train, test), pick))
    last = train_x.shape[0] - 1
    errors = {(layer, r): number_line_error(train_x[layer][pick[0]], train_h,
                                            test_x[layer][pick[1]], test_h, ridge=r)
              for layer in range(1, last + 1) for r in ridges}
    best = min(errors, key=lambda k: np.median(errors[k]))
    lastbest = min((k for k in errors if k[0] == last), key=lambda k: np.median(errors[k]))
    for name, key in (("best layer", best), ("last layer", lastbest)):
        err = errors[key]
        print(f"numeric bearing as a number ({len(train_h)} training, {len(test_h)} test "
              f"prompts), {name} {key[0]} at ridge {key[1]:g}: median {np.median(err):.1f}°, "
              f"{(err > MISREAD_DEG).mean():.0%} more than 10° off")


def answer_probe(engine, test: list, prefix: str) -> None:
    """The engine's own answer to the wrapper on each test prompt, raw and calibrated."""
    options = [*ROSE8, "Stop"]
    t0 = time.perf_counter()
    raw = option_scores(engine, [p.text for p in test], options, prefix=prefix)
    calibrated = raw - option_scores(engine, ["N/A"], options, prefix=prefix)
    print(f"{len(test)} test prompts, answer prefix {prefix!r}, "
          f"{time.perf_counter() - t0:.0f} s")
    print("| answer | class | answered > 10° off (moving) or Stop (hold) | answers |")
    print("|---|---|---|---|")
    share = 0.0
    for name, scores in (("raw", raw), ("calibrated", calibrated)):
        picks = [options[k] for k in scores.argmax(-1).tolist()]
        wrong = [p.heading is not None and (a == "Stop" or heading_error_deg(
            ROSE8_HEADINGS[a], p.heading) > MISREAD_DEG) for p, a in zip(test, picks)]
        for klass in dict.fromkeys(p.klass for p in test):
            rows = [i for i, p in enumerate(test) if p.klass == klass]
            shown = (f"{sum(picks[i] == 'Stop' for i in rows)} of {len(rows)} Stop"
                     if klass == "hold" else f"{np.mean([wrong[i] for i in rows]):.0%}")
            common = ", ".join(f"{a} {n}" for a, n in Counter(picks[i] for i in rows).most_common(3))
            print(f"| {name} | {klass} | {shown} | {common} |")
        moving = [w for w, p in zip(wrong, test) if p.heading is not None]
        share = float(np.mean(moving))
        print(f"| {name} | all moving | {share:.0%} | |")
    print(f"probe_answer_misread={share:.3f}")


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--engine", default="smollm2")
    parser.add_argument("--dtype", default="float32", help="engine dtype of the states")
    parser.add_argument("--per-class", type=int, default=None,
                        help="training prompts per class (default: the recipe's)")
    parser.add_argument("--test-per-class", type=int, default=16)
    parser.add_argument("--ridge", type=float, nargs="+", default=[10.0, 100.0, 1000.0])
    parser.add_argument("--cue", default=None, help="text after the prompt (default: the recipe's)")
    parser.add_argument("--answer", default=None, metavar="PREFIX",
                        help='score the engine\'s own answer after PREFIX (e.g. "Answer:") '
                             "instead of fitting the probe")
    args = parser.parse_args(argv)
    recipe = recipe_config()
    cue = recipe.traces.cue if args.cue is None else args.cue
    per_class = recipe.data.prompts_per_class if args.per_class is None else args.per_class
    engine = make_engine(dataclasses.replace(engine_config(args.engine), dtype=args.dtype))
    corpus = build_corpus(recipe.data.corpus_seed)
    classes = list(recipe.data.classes)

    def moving(split: str, n: int) -> list:
        return [p for p in draw_prompts(corpus, classes=classes, split=split, per_class=n,
                                        seed=recipe.seed) if p.heading is not None]

    if args.answer is not None:
        answer_probe(engine, draw_prompts(corpus, classes=classes, split="test",
                                          per_class=args.test_per_class, seed=recipe.seed),
                     args.answer)
        return
    train, test = moving("train", per_class), moving("test", args.test_per_class)
    suffix = engine.tokenizer(cue, add_special_tokens=False)["input_ids"] if cue else []
    t0 = time.perf_counter()
    train_x, test_x = (layer_states(engine, ps, suffix=suffix) for ps in (train, test))
    print(f"engine {args.engine} ({args.dtype}), {len(train)} moving training and {len(test)} "
          f"moving test prompts of {len(classes)} classes, cue {cue!r}; states in "
          f"{time.perf_counter() - t0:.0f} s, {torch.get_num_threads()} threads, CPU "
          f"{cpu_flags()}; baseline: the last layer")
    print("| ridge | layer | median heading error | read > 10° off |")
    print("|---|---|---|---|")
    best = (np.inf, None, None)
    train_h, test_h = [p.heading for p in train], [p.heading for p in test]
    for ridge in args.ridge:
        for layer in range(1, train_x.shape[0]):
            err = bearing_head_error(train_x[layer], train_h, test_x[layer], test_h, ridge=ridge)
            misread = float((err > MISREAD_DEG).mean())
            if layer == train_x.shape[0] - 1 or misread < best[0]:
                print(f"| {ridge:g} | {layer} | {np.median(err):.1f}° | {misread:.0%} |")
            if misread < best[0]:
                best = (misread, layer, ridge)
    print(f"best: layer {best[1]} at ridge {best[2]:g}")
    per_class_table(train_x, train, test_x, test, layer=best[1], ridge=best[2])
    number_line(train_x, train, test_x, test, ridges=args.ridge)
    print(f"probe_best_misread={best[0]:.3f}")


if __name__ == "__main__":
    main()

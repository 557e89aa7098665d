"""How faithfully the fold carries the reader variant's reading into the paper's wiring.

    python benchmarks/fold_fidelity.py outputs/demo/reader/checkpoints/last.pt
    python benchmarks/fold_fidelity.py <ckpt> --steps 3000 10000

The language stage starts the paper's wiring (``model.context=latent``) from a reader
variant (``model.context=command``) checkpoint: its anchor reader R is distilled into an MLP
student S on blends of the training programs' z with noise (``compass_rl.training.fold``), and S is
folded exactly into the backbone's input MLP. Whatever S reads differently from R, the
paper's wiring flies differently from the reader variant before its first update. This
benchmark distils S once per ``--steps`` entry (``pretrain.fold_steps``) from the
checkpoint's reader, on its run's training programs, and reads the run's test prompts
(never trained on) with R and with S, f at rest. Cells: the median and largest heading gap
between S's and R's estimates over the moving test prompts, how many S reads more than 2°
from R, the test prompts S misreads (> 10° from the commanded heading) against R's, and
Hold's fastest estimated stop speed (R, then S). Baseline: the first entry. The last line
is ``fold_gap_median_<last>_vs_<first>=<ratio>``.

``--zero-shot`` also reads the two zero-shot test classes, which no stage trains or validates
on: every concept test prompt (8-point wrapper) and every secondary-intercardinal test prompt
(16-point wrapper), or ``--zero-shot-prompts`` of each spread over its rose, with R and with
each S. Cells: the median heading error, the share in
sector (within half a rose sector: 22.5° and 11.25°) and the median gap S − R; whatever R
reads of these classes and S does not, the paper's wiring loses at the fold. Its last line
is ``fold_zero_shot_concept_median_<last>_vs_reader=<ratio>``.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch
from omegaconf import OmegaConf

from compass_rl.checkpoint import load_checkpoint
from compass_rl.language.corpus import build_corpus
from compass_rl.language.draws import balanced_pick
from compass_rl.evaluation.engine_ceiling import SETS
from compass_rl.evaluation.evaluate import MISREAD_DEG, held_out_flights
from compass_rl.training.fold import FOLD_MIX, FOLD_NOISE, STUDENT_HIDDEN, distil_reader, programs_z
from compass_rl.language.headings import CRUISE_SPEED, heading_error, velocity_to_heading
from compass_rl.training.aids import balance_classes, run_prompts
from compass_rl.policies import load_trained_policy


def per_prompt(est: torch.Tensor, owner: torch.Tensor, n: int) -> tuple[np.ndarray, np.ndarray]:
    """Heading [deg] and speed [m/s] of each prompt's mean estimate over its programs."""
    mean = torch.zeros(n, est.shape[-1]).index_add_(0, owner, est) / torch.bincount(
        owner, minlength=n).unsqueeze(-1)
    return velocity_to_heading(mean[:, :2]).numpy(), (mean[:, 2] * CRUISE_SPEED).numpy()


def row(name: str, test, reader_read, student_read, seconds: float) -> tuple[str, float]:
    """One table row: gaps between S and R, misread prompts of each, Hold's stop speeds."""
    (h_r, s_r), (h_s, s_s) = reader_read, student_read
    moving = np.array([p.heading is not None for p in test])
    truth = np.array([p.heading if p.heading is not None else 0.0 for p in test])
    gap = heading_error(h_s[moving], h_r[moving])
    mis_r = int((heading_error(h_r[moving], truth[moving]) > MISREAD_DEG).sum())
    mis_s = int((heading_error(h_s[moving], truth[moving]) > MISREAD_DEG).sum())
    stop = ~moving
    cell = (f"| {name} | {np.median(gap):.2f}° | {gap.max():.1f}° | {int((gap > 2).sum())} of "
            f"{int(moving.sum())} | {mis_s} (R: {mis_r}) | {s_r[stop].max():.2f} / "
            f"{s_s[stop].max():.2f} m/s | {seconds:.0f} s |")
    return cell, float(np.median(gap))


#: the zero-shot classes ``--zero-shot`` reads: {name: (corpus class, wrapper)}, as the
#: engine's ceiling names them
ZERO_SHOT = {name: SETS[name] for name in ("concept", "secondary")}


def zero_shot_states(checkpoint: str, corpus_seed: int, count: int | None) -> dict[str, tuple]:
    """``{name: (z, owner, headings)}`` of the test prompts of each :data:`ZERO_SHOT` class
    (every one, or ``count`` spread over its rose), read under its wrapper at f = rest."""
    corpus = build_corpus(corpus_seed)
    out = {}
    for name, (klass, rose) in ZERO_SHOT.items():
        prompts = corpus.select(split="test", klass=klass)
        if count is not None:
            prompts = balanced_pick(prompts, count, corpus_seed, sectors=rose)
        policy = load_trained_policy(checkpoint, commands=prompts, rose=rose)
        z, owner = programs_z(policy, prompts)
        out[name] = (z.float().cpu(), owner, np.array([p.heading for p in prompts]))
    return out


def zero_shot_row(name: str, states: dict, reads: dict, student) -> tuple[str, float]:
    """One row over the zero-shot classes: R's and S's error, share in sector, gap S − R
    (``reads``: R's heading of each class's prompts); returns the row and S's concept median."""
    cells, concept = [], 0.0
    for cls, (z, owner, truth) in states.items():
        with torch.no_grad():
            h_s = per_prompt(student(z), owner, len(truth))[0]
        h_r = reads[cls]
        e_r, e_s = heading_error(h_r, truth), heading_error(h_s, truth)
        half = 180.0 / ZERO_SHOT[cls][1]
        cells += [f"{np.median(e_r):.0f}° / {np.mean(e_r <= half):.0%}",
                  f"{np.median(e_s):.0f}° / {np.mean(e_s <= half):.0%}",
                  f"{np.median(heading_error(h_s, h_r)):.1f}°"]
        concept = float(np.median(e_s)) if cls == "concept" else concept
    return f"| {name} | " + " | ".join(cells) + " |", concept


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("checkpoint", help="a model.context=command (reader variant) checkpoint")
    parser.add_argument("--steps", nargs="+", type=int, default=[3000, 10000],
                        help="distillation steps per student (the first is the baseline)")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--zero-shot", action="store_true",
                        help="also read the concept and secondary-intercardinal test prompts")
    parser.add_argument("--zero-shot-prompts", type=int, default=None, metavar="N",
                        help="N test prompts of each zero-shot class, spread over its rose "
                             "(default: all)")
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)

    state = load_checkpoint(args.checkpoint, expect=("config", "fingerprint"))
    if state["fingerprint"].get("context") != "command":
        raise SystemExit(f"{args.checkpoint} is not a model.context=command run: the fold starts "
                         "from the reader variant's checkpoint")
    cfg = OmegaConf.create(state["config"])
    train, _ = run_prompts(cfg)
    test, _ = held_out_flights(cfg)
    policy = load_trained_policy(args.checkpoint, commands=train + test, progress=True)
    z_train, _ = programs_z(policy, balance_classes(train))  # as the fold draws them
    z_test, owner = programs_z(policy, test)
    reader = policy.reader.float().cpu()
    with torch.no_grad():
        reader_read = per_prompt(reader(z_test.float().cpu()), owner, len(test))
    print(f"{args.checkpoint}: {len(z_train)} training programs (classes balanced), "
          f"{len(test)} test prompts; student width {STUDENT_HIDDEN}, noise {FOLD_NOISE}, "
          f"blends {FOLD_MIX}")
    print("| fold steps | median gap S-R | largest | > 2° from R | "
          "S misreads | Hold, fastest: R / S | distillation |")
    print("| --- | --- | --- | --- | --- | --- | --- |")
    gaps, students = [], []
    for steps in args.steps:
        t0 = time.perf_counter()
        student, losses = distil_reader(reader, z_train.float().cpu(), steps=steps, seed=cfg.seed)
        seconds = time.perf_counter() - t0
        with torch.no_grad():
            student_read = per_prompt(student(z_test.float().cpu()), owner, len(test))
        cell, gap = row(f"{steps} (loss {losses[-1]:.5f})", test, reader_read, student_read,
                        seconds)
        print(cell, flush=True)
        gaps.append(gap)
        students.append((steps, student))
    print(f"fold_gap_median_{args.steps[-1]}_vs_{args.steps[0]}="
          f"{gaps[-1] / max(gaps[0], 1e-9):.3f}")
    if args.zero_shot:
        states = zero_shot_states(args.checkpoint, cfg.data.corpus_seed, args.zero_shot_prompts)
        zero_shot(states, reader, students)


def zero_shot(states: dict, reader, students) -> None:
    """The zero-shot classes' table: R and each student S on the test prompts of each."""
    counts = ", ".join(f"{len(v[2])} {k}" for k, v in states.items())
    print(f"zero-shot test prompts ({counts}): median error / in sector of R and S, gap S-R")
    print("| fold steps | concept: R | concept: S | concept gap | secondary: R | "
          "secondary: S | secondary gap |")
    print("| --- | --- | --- | --- | --- | --- | --- |")
    with torch.no_grad():  # R once; each row reads one student
        reads = {cls: per_prompt(reader(z), owner, len(truth))[0]
                 for cls, (z, owner, truth) in states.items()}
    medians = []
    for steps, student in students:
        line, concept = zero_shot_row(str(steps), states, reads, student)
        print(line, flush=True)
        medians.append(concept)
    reader_median = float(np.median(heading_error(reads["concept"], states["concept"][2])))
    print(f"fold_zero_shot_concept_median_{students[-1][0]}_vs_reader="
          f"{medians[-1] / max(reader_median, 1e-9):.3f}")


if __name__ == "__main__":
    main()

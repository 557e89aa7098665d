"""Thinking-trace sampling: one prompt per generate call against calls shared by prompts.

    python benchmarks/trace_sampling.py                     # gemma3-270m, 32-token traces
    python benchmarks/trace_sampling.py --engine tiny --prompts 8 --alone 2 --tokens 4

One trace per prompt (``traces.k=1``, what a recipe samples for its programs) of
``--prompts`` training prompts of the seven classes. Baseline: ``generate_traces`` with one
prompt per call (the default, whose regenerated entries reproduce the originals exactly),
timed on the first ``--alone`` prompts. Measured: ``mix_prompts=True``, up to each
``--batch`` size of traces of prompts of one length per call, on the rest; and one sampling
step (temperature, top-k, top-p and the pick) over the engine's whole vocabulary with
transformers' warpers against the same step on the top-k candidates, for the first
``--batch`` size of rows. All in one process, float32 unless ``--dtype``. The last line is
``trace_sampling_mixed_speedup_vs_one_prompt=<ratio>`` (seconds per trace, the fastest
batch size).
"""

from __future__ import annotations

import argparse
import dataclasses
import itertools
import tempfile
import time

import torch

from compass_rl.language.corpus import build_corpus
from compass_rl.language.engines import engine_config, make_engine
from compass_rl.precision import cpu_flags
from compass_rl.language.traces import (TRAINING_CLASSES, SamplingConfig, TraceStore, RowSampler,
                               generate_traces)


def per_trace(engine, prompts, sampling, **kwargs) -> float:
    """Seconds per trace of ``generate_traces`` on ``prompts`` into a fresh store."""
    with tempfile.TemporaryDirectory() as scratch:
        store = TraceStore(scratch, engine=engine.identity)
        t0 = time.perf_counter()
        generate_traces(engine, store, prompts, k=1, sampling=sampling, progress=False, **kwargs)
        return (time.perf_counter() - t0) / len(prompts)


def sampler_step_ms(sampling, rows: int, vocab: int, repeats: int = 5) -> tuple[float, float]:
    """Milliseconds of one sampling step over ``vocab`` logits: full warpers, top-k path."""
    sampler = RowSampler(sampling, list(range(rows)), "cpu")
    scores = torch.randn(rows, vocab, generator=torch.Generator().manual_seed(0)) * 3
    u = torch.rand(rows, 1, dtype=torch.float64)
    out = []
    for pick in (lambda: sampler.pick_full(None, scores, u),
                 lambda: sampler.pick_among_top_k(scores, u)):
        pick()
        t0 = time.perf_counter()
        for _ in range(repeats):
            pick()
        out.append((time.perf_counter() - t0) / repeats * 1e3)
    return out[0], out[1]


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--engine", default="gemma3-270m")
    parser.add_argument("--dtype", default="float32", help="engine dtype")
    parser.add_argument("--prompts", type=int, default=128, help="training prompts, one trace each")
    parser.add_argument("--alone", type=int, default=8,
                        help="of them, sampled one prompt per call (the baseline)")
    parser.add_argument("--batch", type=int, nargs="+", default=[16, 64],
                        help="traces per shared call, one run each")
    parser.add_argument("--tokens", type=int, default=32, help="trace length (max_new_tokens)")
    args = parser.parse_args(argv)
    if not 1 <= args.alone < args.prompts or min(args.batch) < 1 or args.tokens < 1:
        raise SystemExit("need 1 <= --alone < --prompts, --batch >= 1 and --tokens >= 1")
    engine = make_engine(dataclasses.replace(engine_config(args.engine), dtype=args.dtype))
    corpus = build_corpus(0)
    pool = [[p.text for p in corpus.select(split="train", klass=k)] for k in TRAINING_CLASSES]
    turns = itertools.zip_longest(*pool)  # the classes in turn, each until it runs out
    prompts = list(dict.fromkeys(t for group in turns for t in group if t))[: args.prompts]
    sampling = SamplingConfig(max_new_tokens=args.tokens)
    vocab = engine.model.get_input_embeddings().weight.shape[0]
    print(f"engine {args.engine} ({args.dtype}), vocabulary {vocab}, {len(prompts)} prompts, "
          f"{args.tokens}-token traces, {torch.get_num_threads()} threads, CPU {cpu_flags()}")
    alone = per_trace(engine, prompts[: args.alone], sampling)
    mixed = {b: per_trace(engine, prompts[args.alone:], sampling, batch_size=b,
                          mix_prompts=True) for b in args.batch}
    rows = args.batch[0]
    full, top = sampler_step_ms(sampling, rows, vocab)
    print("| measure | value | ratio |\n| --- | --- | --- |")
    print(f"| one prompt per call (baseline) | {alone:.2f} s / trace | 1.00× |")
    for b, seconds in mixed.items():
        print(f"| prompts of one length share a call (up to {b}) | {seconds:.2f} s / trace "
              f"| {alone / seconds:.1f}× faster |")
    print(f"| sampling step, {rows} rows: warpers over the vocabulary | {full:.1f} ms | 1.00× |")
    print(f"| sampling step, {rows} rows: on the top-k candidates | {top:.1f} ms | "
          f"{full / top:.1f}× faster |")
    print(f"trace_sampling_mixed_speedup_vs_one_prompt={alone / min(mixed.values()):.2f}")


if __name__ == "__main__":
    main()

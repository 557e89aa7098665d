"""DAgger collection throughput against the number of collector worker processes.

    python benchmarks/collection_workers.py                     # oracle stage, W = 0 1 2
    python benchmarks/collection_workers.py --workers 0 1 2 4 --engine tiny --rounds 5

Times the DAgger rounds of ``recipes/dagger_bc.py`` as its ``collector.workers=W`` runs
them, built with the recipe's own parts (``compass_rl.training.parts``: envs, policy,
expert, buffers, collectors) from its composed config: W = 0 is the in-process
``DAggerCollector`` (the baseline), W >= 1 the ``MultiProcessDAggerCollector`` (a torchrl
``MultiSyncCollector`` of W processes). As in the recipe, every worker flies its own
``--fleets`` fleets, so a round of W workers collects W times the fleet-steps of one
(weak scaling: more data per round, not the same data sooner). A round is one ``collect``
call: the weight and β sync, one episode of every fleet, the buffer's extend. One round
warms up (the workers' start, the first forward), then the median of ``--rounds`` rounds
is reported as fleet-steps and robot-steps per second.

Stages: ``oracle`` (MAST on the true command, no LM) always; ``--engine NAME`` adds the
``language`` stage (z read by that engine, f at rest; untrained weights: the time does not
depend on them). torchrl runs each worker process with ``num_sub_threads`` torch threads
(1 unless given; the recipe does not give it) and this process with ``max(1, threads - W)``
while the collector lives; the header prints the values it used (``--threads 1`` runs the
baseline on one thread, as each worker). W processes share the machine's cores, so W above
the core count cannot scale. The last lines are
``collection_workers_<W>_fleet_steps_per_s=<x>`` for every W of the oracle stage (and
``collection_language_workers_<W>_...`` with ``--engine``), then
``collection_workers_<last W>_speedup_vs_<first W>=<ratio>``.
"""

from __future__ import annotations

import argparse
import os
import statistics
import tempfile
import time
from pathlib import Path

import torch
from omegaconf import OmegaConf

from compass_rl.envs.dynamics import OBS_DIM
from compass_rl.evaluation.flight import make_expert
from compass_rl.expert import expert_config_from
from compass_rl.precision import cpu_flags, dtype_name, keep_freed_memory
from compass_rl.training.aids import balance_classes, run_prompts
from compass_rl.training.parts import (make_buffers, make_collectors, make_team_envs,
                                       make_training_policy, shutdown_collectors)
from language_probe import recipe_config  # the recipe's composed config (a sibling script)


def stage_config(stage: str, args, scratch: Path):
    """The recipe's config of ``stage`` (its preset) at the benchmark's sizes."""
    overrides = [f"preset={stage}", f"env.team_sizes=[{args.robots}]", f"env.fleets={args.fleets}",
                 f"env.episode_seconds={args.episode_seconds}",
                 f"data.prompts_per_class={args.prompts_per_class}", "progress=false",
                 f"out_dir={scratch / stage}", f"traces.dir={scratch / 'traces'}", *args.set]
    if stage != "oracle":
        overrides.insert(1, f"engine={args.engine}")
    cfg = recipe_config(overrides)
    OmegaConf.resolve(cfg)
    return cfg


def build_stage(cfg):
    """The recipe's envs, policy (fresh weights), relabelling expert and training prompts."""
    train_prompts, _ = run_prompts(cfg)
    envs = make_team_envs(cfg, "cpu")
    policy = make_training_policy(cfg, obs_dim=OBS_DIM, prompts=train_prompts)
    expert = make_expert(config=expert_config_from(OmegaConf.to_container(cfg.expert)),
                         env_config=next(iter(envs.values())).config, relabel=True)
    return envs, policy, expert, balance_classes(train_prompts)


def time_rounds(cfg, parts, workers: int, *, rounds: int, threads: int, scratch: Path) -> dict:
    """``rounds`` timed collection rounds (after one warm-up) with ``collector.workers``."""
    envs, policy, expert, prompts = parts
    torch.set_num_threads(threads)  # torchrl moves this process's threads while it runs
    cfg.collector.workers = workers
    buffers = make_buffers(cfg, envs, scratch / f"buffer-{cfg.stage}-W{workers}")
    collectors = make_collectors(cfg, envs=envs, policy=policy, expert=expert, buffers=buffers,
                                 prompts=prompts)
    (collector,) = collectors.values()
    generator = torch.Generator().manual_seed(cfg.seed)
    seconds, fleet_steps = [], 0
    try:
        collector.collect(beta=cfg.dagger.start, generator=generator)  # warm-up
        for _ in range(rounds):
            t0 = time.perf_counter()
            fleet_steps = collector.collect(beta=cfg.dagger.start,
                                            generator=generator)["fleet_steps"]
            seconds.append(time.perf_counter() - t0)
        inner = getattr(collector, "collector", None)  # the torchrl MultiSyncCollector
        worker_threads = getattr(inner, "num_sub_threads", None)
        main_threads = torch.get_num_threads()
    finally:
        shutdown_collectors(collectors)
    median = statistics.median(seconds)
    return {"seconds": median, "fleet_steps": fleet_steps,
            "fleet_steps_per_s": fleet_steps / median,
            "robot_steps_per_s": fleet_steps * cfg.env.team_sizes[0] / median,
            "worker_threads": worker_threads, "main_threads": main_threads}


def threads_note(results: dict, threads: int) -> str:
    """What torchrl gave the workers and this process, from the collectors it ran."""
    notes = sorted({(w, r["worker_threads"], r["main_threads"])
                    for (_, w), r in results.items() if w > 0})
    parts = [f"W = {w}: {sub} torch thread(s) per worker, {main} here" for w, sub, main in notes]
    return f"torch threads here: {threads}" + ("; " + ", ".join(parts) if parts else "")


def print_report(results: dict, args, cores: int, threads: int, dtype: str) -> None:
    """The header, the markdown table (ratios against the first W) and the key=value lines."""
    base = args.workers[0]
    stages = list(dict.fromkeys(s for s, _ in results))
    print(f"N = {args.robots}, {args.fleets} fleets per worker, {args.episode_seconds:g} s "
          f"episodes, median of {args.rounds} rounds after one warm-up, compute_dtype {dtype}; "
          f"{cores} cores, CPU {cpu_flags()}; {threads_note(results, threads)}; baseline: "
          f"W = {base} in the same process; the W processes share the {cores} cores, so W > "
          f"{cores} cannot scale here")
    print("| stage | workers W | fleet-steps per round | round s (median) | fleet-steps/s "
          "| robot-steps/s | vs baseline |")
    print("|---|---|---|---|---|---|---|")
    rate = {key: r["fleet_steps_per_s"] for key, r in results.items()}
    for (stage, w), r in results.items():
        ratio = rate[stage, w] / rate[stage, base]
        label = "in process" if w == 0 else f"{w} process{'es' if w > 1 else ''}"
        print(f"| {stage} | {w} ({label}) | {r['fleet_steps']} | {r['seconds']:.3f} "
              f"| {rate[stage, w]:,.0f} | {r['robot_steps_per_s']:,.0f} | {ratio:.2f}× |")
    for stage in stages:
        prefix = "collection" if stage == "oracle" else f"collection_{stage}"
        for w in args.workers:
            print(f"{prefix}_workers_{w}_fleet_steps_per_s={rate[stage, w]:.1f}")
    last = args.workers[-1]
    if len(args.workers) > 1:
        print(f"collection_workers_{last}_speedup_vs_{base}="
              f"{rate['oracle', last] / rate['oracle', base]:.2f}")


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--workers", type=int, nargs="+", default=[0, 1, 2],
                        help="collector.workers values (the first is the baseline; 0: in process)")
    parser.add_argument("--engine", default=None,
                        help="also time the language stage on this engine (e.g. tiny)")
    parser.add_argument("--robots", type=int, default=64, help="robots per fleet N")
    parser.add_argument("--fleets", type=int, default=4, help="fleets per worker (env.fleets)")
    parser.add_argument("--episode-seconds", type=float, default=10.0)
    parser.add_argument("--prompts-per-class", type=int, default=8)
    parser.add_argument("--rounds", type=int, default=5, help="timed rounds (median)")
    parser.add_argument("--threads", type=int, default=None, help="torch threads here")
    parser.add_argument("--set", nargs="*", default=[], metavar="KEY=VALUE",
                        help="further overrides of the recipe's config")
    args = parser.parse_args(argv)
    if args.rounds < 1 or args.robots < 2 or min(args.workers) < 0 or args.fleets < 1:
        raise SystemExit("--rounds and --fleets must be >= 1, --robots >= 2, --workers >= 0")
    args.workers = list(dict.fromkeys(args.workers))
    keep_freed_memory()
    if args.threads:
        torch.set_num_threads(args.threads)
    threads = torch.get_num_threads()
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    results, dtype = {}, None
    with tempfile.TemporaryDirectory() as tmp:
        scratch = Path(tmp)
        for stage in ["oracle", *(["language"] if args.engine else [])]:
            cfg = stage_config(stage, args, scratch)
            torch.manual_seed(cfg.seed)
            parts = build_stage(cfg)
            dtype = dtype or dtype_name(parts[1].backbone.compute_dtype)
            for w in args.workers:
                results[stage, w] = time_rounds(cfg, parts, w, rounds=args.rounds,
                                                threads=threads, scratch=scratch)
            for env in parts[0].values():
                env.close()
    print_report(results, args, cores, threads, dtype)


if __name__ == "__main__":
    main()

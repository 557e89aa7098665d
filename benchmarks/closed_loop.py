"""One COMPASS flight at N = 1024 for 30 s on SmolLM2, broken down by component.

    python benchmarks/closed_loop.py                        # smollm2, N = 1024, 30 s
    python benchmarks/closed_loop.py --engine tiny --robots 64 --duration 5

The full loop (stage ``loop``: f = rest + ψ(π) refreshed at 1 Hz, MAST at 10 Hz) with the
embedded default's modules (MAST 4 x 256, the command reader, ℓ of the engine), flown under
"go east": 300 control and 30 reasoning steps. Timing does not depend on the weights, so
they are the untrained initial ones. Each robot reads one of ``--traces`` programs (the
wrapped prompt, ``--trace-tokens`` trace tokens, the cue). Rows: prefix computation (the
programs through the first ℓ layers, once), latent updates (the two-token steps), the
backbone (MAST tokens + action head), the env, and the rest of the policy (reader, ψ,
bookkeeping). Baseline: the budget of 600 s on this machine's 2 CPU cores. The last line
is ``closed_loop_N1024_30s_seconds=<s>`` (N and duration as flown).
"""

from __future__ import annotations

import argparse
import functools
import time

import torch

from compass_rl.config import EnvConfig
from compass_rl.engines import engine_config, make_engine
from compass_rl.envs import make_env
from compass_rl.envs.builders import make_schedule
from compass_rl.envs.dynamics import OBS_DIM
from compass_rl.flight import fly
from compass_rl.modules import unique_programs
from compass_rl.training import build_policy

BUDGET_S = 600.0


def timed(fn, totals: dict, name: str):
    """``fn`` that adds its wall time to ``totals[name]``."""
    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        t0 = time.perf_counter()
        try:
            return fn(*args, **kwargs)
        finally:
            totals[name] = totals.get(name, 0.0) + time.perf_counter() - t0
    return wrapper


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--engine", default="smollm2")
    parser.add_argument("--robots", type=int, default=1024)
    parser.add_argument("--duration", type=float, default=30.0, help="seconds of flight")
    parser.add_argument("--traces", type=int, default=1, help="distinct programs in the fleet")
    parser.add_argument("--trace-tokens", type=int, default=0,
                        help="trace tokens per program (the default config has none)")
    parser.add_argument("--threads", type=int, default=None)
    args = parser.parse_args(argv)
    if args.robots < 1 or args.duration <= 0 or args.traces < 1 or args.trace_tokens < 0:
        raise SystemExit("--robots and --traces must be >= 1, --duration > 0, "
                         "--trace-tokens >= 0")
    if args.threads:
        torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    totals: dict[str, float] = {}
    t0 = time.perf_counter()
    engine = make_engine(engine_config(args.engine))
    t_engine = time.perf_counter() - t0

    # the programs: wrapped prompt ‖ trace ‖ cue, as the recipe builds them
    gen = torch.Generator().manual_seed(0)
    vocab = engine.model.get_input_embeddings().weight.shape[0]
    prompt = engine.prompt_ids("go east")
    cue = engine.tokenizer("The fleet should fly", add_special_tokens=False)["input_ids"]
    programs, _ = unique_programs(
        [prompt + torch.randint(vocab, (args.trace_tokens,), generator=gen).tolist() + cue
         for _ in range(args.traces)] if args.trace_tokens else [prompt + cue])
    schedule = make_schedule(command="go east")
    rows = {schedule.commands[0].prompt_index: list(range(len(programs)))}
    t0 = time.perf_counter()
    policy = build_policy(stage="loop", policy_name="mast", policy_settings={}, obs_dim=OBS_DIM,
                          engine=engine, programs=programs, rows=rows, context="command",
                          reader_anchors=8, feedback_rest=".")
    totals["prefix computation"] = time.perf_counter() - t0
    policy.eval()

    env = make_env(config=EnvConfig(n_agents=args.robots, batch_size=1), schedule=schedule)
    policy.reasoner.step = timed(policy.reasoner.step, totals, "latent updates")
    policy.backbone.tokens = timed(policy.backbone.tokens, totals, "backbone")
    policy.backbone.act = timed(policy.backbone.act, totals, "backbone")
    policy.forward = timed(policy.forward, totals, "policy")
    env._step = timed(env._step, totals, "env")
    t0 = time.perf_counter()
    rollout = fly(env, policy, duration=args.duration)
    t_flight = time.perf_counter() - t0
    env.close()
    steps = rollout.shape[1]
    reasoning = -(-steps // policy.reason_every)
    totals["rest of the policy"] = (totals.pop("policy") - totals["latent updates"]
                                    - totals["backbone"])
    total = totals["prefix computation"] + t_flight

    print(f"engine {engine.config.name} (ell={engine.ell}), N = {args.robots}, "
          f"{args.duration:g} s: {steps} control and {reasoning} reasoning steps, "
          f"{len(programs)} program(s) of {len(programs[0])} tokens, "
          f"{torch.get_num_threads()} threads (engine load {t_engine:.1f} s, not counted); "
          f"baseline: the {BUDGET_S:.0f} s budget")
    print("| component | seconds | per step | share | of the budget |\n|---|---|---|---|---|")
    per = {"prefix computation": 1, "latent updates": reasoning, "backbone": steps, "env": steps,
           "rest of the policy": steps}
    for name in ("prefix computation", "latent updates", "backbone", "env", "rest of the policy"):
        t = totals[name]
        print(f"| {name} | {t:.1f} | {t / per[name] * 1e3:.1f} ms | {t / total:.0%} | "
              f"{t / BUDGET_S:.3f} |")
    other = t_flight - sum(totals[k] for k in totals if k != "prefix computation")
    print(f"| rollout overhead (torchrl, tensordicts) | {other:.1f} | {other / steps * 1e3:.1f} ms"
          f" | {other / total:.0%} | {other / BUDGET_S:.3f} |")
    print(f"| total | {total:.1f} | - | 100% | {total / BUDGET_S:.3f} |")
    print(f"closed_loop_N{args.robots}_{args.duration:g}s_seconds={total:.1f}")


if __name__ == "__main__":
    main()

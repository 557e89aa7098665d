"""Agent-steps per second: the native env against the VMAS backend (same dynamics).

    python benchmarks/env_step.py [--fleets 32] [--native-steps 50] [--vmas-steps 3]

Both backends step B fleets with the same random actions in this one process, after a
warm-up. Baseline: VMAS through ``torchrl.envs.libs.vmas.VmasEnv`` with the same scenario
(same observation code). VMAS's step cost is dominated by Python loops over agents and
barely grows with B, while the native env's grows with B * N, so the ratio depends on B:
the table shows each B. The last line, ``env_speedup_vs_vmas_N1024=<ratio>`` (target
>= 100), is for the first ``--fleets`` value (default 1: one fleet, as ``fly.py`` and the
evaluation recipes fly N = 1024).
"""

import argparse
import time

import torch
from torchrl.envs.libs.vmas import VmasEnv

from compass_rl import keys
from compass_rl.config import EnvConfig
from compass_rl.envs import make_env
from compass_rl.envs.builders import make_schedule
from compass_rl.envs.vmas_scenario import LanguageFlockingScenario


def agent_steps_per_s(env, *, n_agents: int, fleets: int, steps: int) -> float:
    td = env.reset()
    action = torch.rand(fleets, n_agents, 2) * 2 - 1
    td.set(keys.ACTION, action)
    env.step(td)  # warm-up
    start = time.perf_counter()
    for _ in range(steps):
        td.set(keys.ACTION, action)
        td = env.step(td)["next"]
    return fleets * n_agents * steps / (time.perf_counter() - start)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--fleets", type=int, nargs="+", default=[1, 32],
                        help="fleets B stepped in parallel (one table block each)")
    parser.add_argument("--native-steps", type=int, default=50, help="timed native steps")
    parser.add_argument("--vmas-steps", type=int, default=3, help="timed VMAS steps (slow)")
    parser.add_argument("--sizes", type=int, nargs="+", default=[64, 256, 1024], help="N values")
    args = parser.parse_args()
    torch.set_num_threads(max(1, torch.get_num_threads()))
    rows = []
    for fleets in args.fleets:
        for n in args.sizes:
            native = make_env(config=EnvConfig(n_agents=n, batch_size=fleets),
                              schedule=make_schedule(command="go east"))
            vmas = VmasEnv(LanguageFlockingScenario(), num_envs=fleets, continuous_actions=True,
                           n_agents=n, seed=0)
            rate_native = agent_steps_per_s(native, n_agents=n, fleets=fleets,
                                            steps=args.native_steps)
            rate_vmas = agent_steps_per_s(vmas, n_agents=n, fleets=fleets, steps=args.vmas_steps)
            rows.append((fleets, n, rate_native, rate_vmas, rate_native / rate_vmas))
            vmas.close()
            native.close()
    print(f"baseline = VMAS (VmasEnv, same scenario); {torch.get_num_threads()} torch threads")
    print(f"{'B':>4} | {'N':>6} | {'native agent-steps/s':>21} | {'VMAS agent-steps/s':>19} | "
          f"{'speed-up':>9}")
    print("-" * 73)
    for fleets, n, a, b, r in rows:
        print(f"{fleets:>4} | {n:>6} | {a:>21,.0f} | {b:>19,.0f} | {r:>8.1f}x")
    for fleets, n, _, _, r in rows:
        if n == 1024 and fleets != args.fleets[0]:
            print(f"env_speedup_vs_vmas_N1024_B{fleets}={r:.1f}")
    headline = [r for fleets, n, _, _, r in rows if n == 1024 and fleets == args.fleets[0]]
    if headline:
        print(f"env_speedup_vs_vmas_N1024={headline[0]:.1f}")


if __name__ == "__main__":
    main()

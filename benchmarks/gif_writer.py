"""Seconds to write a flight's GIF: ``compass_rl.evaluation.plots.flight_animation`` against the
matplotlib ``FuncAnimation`` + ``PillowWriter`` writer it replaced (the baseline below).

    python benchmarks/gif_writer.py [--n-agents 64] [--duration 30] [--every 2] [--repeats 1]

Both writers draw the same trajectory in this one process: one expert flight of
``--n-agents`` robots for ``--duration`` seconds (``"head northeast"``, then ``stop`` for
the last third, so the frames hold both title forms and the arrow comes and goes), one frame
per ``--every`` states at 10 frames per second, as ``fly.py animate=true`` writes it. The
table gives each writer's best time of ``--repeats``, the frames, their size in pixels and
the file size, and the ratio; the first lines name the CPU and the date.
"""

import argparse
import datetime
import os
import platform
import subprocess
import tempfile
import time
from pathlib import Path

import numpy as np
from PIL import Image

from compass_rl.evaluation.plots import _graph_segments, _heading_text, flight_animation, plt


def baseline_animation(traj, path, *, r_c: float = 4.0, title: str = "", fps: int = 10,
                       every: int = 2) -> Path:
    """The replaced writer: matplotlib's FuncAnimation saved with its PillowWriter."""
    import logging

    from matplotlib.animation import FuncAnimation, PillowWriter
    from matplotlib.collections import LineCollection

    logging.getLogger("matplotlib.animation").setLevel(logging.WARNING)
    path = Path(path)
    frames = list(range(0, traj.pos.shape[0], max(1, every)))
    speed = np.linalg.norm(traj.vel, axis=-1)
    com = traj.pos.mean(axis=1)
    lo, hi = traj.pos.reshape(-1, 2).min(0) - 2, traj.pos.reshape(-1, 2).max(0) + 2
    fig, ax = plt.subplots(figsize=(6, 6), constrained_layout=True)
    ax.set_xlim(lo[0], hi[0])
    ax.set_ylim(lo[1], hi[1])
    ax.set_aspect("equal")
    ax.set_xlabel("x, east [m]")
    ax.set_ylabel("y, north [m]")
    edges = ax.add_collection(LineCollection([], colors="0.7", linewidths=0.3))
    size = max(2.0, 40.0 / np.sqrt(traj.pos.shape[1]))
    dots = ax.scatter(traj.pos[0, :, 0], traj.pos[0, :, 1], s=size, c=speed[0], cmap="viridis",
                      vmin=0.0, vmax=max(float(speed.max()), 1e-6), zorder=3)
    fig.colorbar(dots, ax=ax, shrink=0.7, label="speed [m/s]")
    (trail,) = ax.plot([], [], color="red", linewidth=1.2, zorder=4)
    label = ax.set_title(title)
    arrow = [None]

    def draw(k):
        edges.set_segments(_graph_segments(traj.pos[k], r_c))
        dots.set_offsets(traj.pos[k])
        dots.set_array(speed[k])
        trail.set_data(com[: k + 1, 0], com[: k + 1, 1])
        if arrow[0] is not None:
            arrow[0].remove()
            arrow[0] = None
        heading, target = traj.target_heading[k], traj.target_speed[k]
        if np.isfinite(heading) and target > 0:
            h = np.radians(heading)
            arrow[0] = ax.annotate("", xy=(com[k, 0] + 6 * np.sin(h), com[k, 1] + 6 * np.cos(h)),
                                   xytext=(com[k, 0], com[k, 1]), zorder=5,
                                   arrowprops={"arrowstyle": "->", "color": "tab:green"})
        label.set_text(f"{title}  t = {k * traj.dt:.1f} s  commanded "
                       f"{_heading_text(heading)}, {target:.1f} m/s")
        return dots, edges, trail

    anim = FuncAnimation(fig, draw, frames=frames, blit=False)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp{path.suffix}")
    anim.save(tmp, writer=PillowWriter(fps=fps))
    tmp.replace(path)
    plt.close(fig)
    return path


def expert_flight(n_agents: int, duration: float):
    """One expert flight's trajectory (the command switches to stop at two thirds)."""
    from compass_rl.config import EnvConfig
    from compass_rl.envs.builders import make_schedule
    from compass_rl.expert import EXPERTS
    from compass_rl.evaluation.flight import FlightSetup, fly_and_score, make_flight_policy
    from compass_rl.evaluation.metrics import Trajectory

    config = EnvConfig(n_agents=n_agents, batch_size=1, seed=0)
    schedule = make_schedule(command="head northeast", switch_to="stop",
                             switch_at=round(2 * duration / 3, 1))
    policy = make_flight_policy("expert", FlightSetup(env_config=config,
                                                      expert_config=EXPERTS["paper"],
                                                      schedule=schedule))
    rollout, _ = fly_and_score(policy, env_config=config, schedule=schedule, duration=duration,
                               settle_window=min(10.0, duration))
    return Trajectory.from_rollout(rollout, dt=config.dt), config.r_c


def cpu_name() -> str:
    """lscpu's model name, with its CPU family and model (a VM may show only the vendor's
    line name)."""
    try:
        out = subprocess.run(["lscpu"], capture_output=True, text=True, check=True).stdout
    except (OSError, subprocess.CalledProcessError):
        return platform.processor() or platform.machine()
    fields = dict(line.split(":", 1) for line in out.splitlines() if ":" in line)
    fields = {k.strip(): v.strip() for k, v in fields.items()}
    return (f"{fields.get('Model name', platform.machine())} (family "
            f"{fields.get('CPU family', '?')}, model {fields.get('Model', '?')})")


def timed(write, repeats: int) -> tuple[float, Path]:
    best, path = float("inf"), None
    for _ in range(repeats):
        start = time.perf_counter()
        path = write()
        best = min(best, time.perf_counter() - start)
    return best, path


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n-agents", type=int, default=64, help="robots flown")
    parser.add_argument("--duration", type=float, default=30.0, help="flight length [s]")
    parser.add_argument("--every", type=int, default=2, help="states per frame")
    parser.add_argument("--repeats", type=int, default=1, help="timed writes per writer (best)")
    args = parser.parse_args()
    traj, r_c = expert_flight(args.n_agents, args.duration)
    title = f'expert: "head northeast", N = {args.n_agents}'
    print(f"cpu: {cpu_name()}, {os.cpu_count()} cores")
    print(f"date: {datetime.datetime.now().astimezone().isoformat(timespec='seconds')}")
    print(f"flight: {args.n_agents} robots, {traj.pos.shape[0]} states, every {args.every}")
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        writers = {"baseline (FuncAnimation + PillowWriter)": lambda: baseline_animation(
                       traj, Path(tmp) / "baseline.gif", r_c=r_c, title=title, every=args.every),
                   "flight_animation": lambda: flight_animation(
                       traj, Path(tmp) / "new.gif", r_c=r_c, title=title, every=args.every,
                       progress=False)}
        for name, write in writers.items():
            seconds, path = timed(write, args.repeats)
            with Image.open(path) as gif:
                rows.append((name, seconds, gif.n_frames, gif.size, path.stat().st_size))
    print()
    print(f"| {'writer':<40} | {'s':>7} | frames | {'pixels':>9} | {'MB':>5} |")
    print(f"|{'-' * 42}|{'-' * 9}|{'-' * 8}|{'-' * 11}|{'-' * 7}|")
    for name, seconds, frames, (w, h), size in rows:
        print(f"| {name:<40} | {seconds:7.2f} | {frames:6d} | {f'{w}x{h}':>9} | "
              f"{size / 1e6:5.2f} |")
    print()
    print(f"gif_writer_speedup={rows[0][1] / rows[1][1]:.1f}")


if __name__ == "__main__":
    main()

"""Fly the released COMPASS weights on a handful of commands and print a report.

    python recipes/demo.py                                   # what `make demo` runs
    python recipes/demo.py checkpoint=outputs/train/compass/release out_dir=outputs/demo-mine
    python recipes/demo.py n_agents=16 duration=4 'flights={plain: {klass: plain, command: go N}}'

One flight per training class, a concept (zero-shot), a stop switch mid-flight and one
fleet of 1024 robots (demo.yaml). Each flight writes ``<out_dir>/<name>/metrics.json`` and
``headline.png``; ``gif`` names the flight drawn as ``flight.gif``; ``report.md`` holds the
table logged at the end (stderr), with the release's own test-flight figures under it;
stdout is one JSON line: the report's path and every flight's row.
"""

if __name__ == "__main__":  # --help and misspelt keys are answered before torch is imported
    from compass_rl.cli import preflight
    from compass_rl.inputs import check_flight_settings

    preflight(__file__, "config/flight", "demo", checks=(check_flight_settings,))

import json
import time
from pathlib import Path

import hydra
from omegaconf import DictConfig, OmegaConf

from compass_rl.cli import emit_result, run_folder
from compass_rl.config import EnvConfig, dataclass_from_mapping
from compass_rl.envs.builders import make_schedule
from compass_rl.errors import one_line_errors
from compass_rl.evaluation.flight import fly_and_score, summarise
from compass_rl.inputs import check_flight_settings
from compass_rl.io import staged_folder, write_json_atomic, write_text_atomic
from compass_rl.log import get_logger
from compass_rl.evaluation.metrics import Trajectory
from compass_rl.evaluation.plots import flight_animation, headline_figure, save_figure
from compass_rl.precision import keep_freed_memory, without_lm_gradients
from compass_rl.release import MANIFEST, release_folder, resolve_checkpoint
from compass_rl.policies import load_trained_policy

log = get_logger("compass_rl.demo")
#: A flight is read right when its heading is within this many degrees (moving) or its
#: fleet is slower than this speed (stop), over the settled window.
MISREAD_DEG, STOP_SPEED = 10.0, 0.1
FLIGHT_KEYS = {"klass", "command", "switch_to", "switch_at", "n_agents", "duration",
               "settle_window"}


@hydra.main(version_base="1.3", config_path="config/flight", config_name="demo")
@one_line_errors
def main(cfg: DictConfig) -> None:
    keep_freed_memory()
    OmegaConf.resolve(cfg)
    t_start = time.time()
    check_flight_settings(cfg)
    out_dir = run_folder(cfg.out_dir)  # -m: each job in out_dir/<job number>
    if (out_dir / "report.md").exists() and not cfg.overwrite:
        raise SystemExit(f"out_dir={str(out_dir)!r} holds a demo report: give another out_dir, "
                         "or overwrite=true to replace it")
    flights = {name: dict(spec) for name, spec in cfg.flights.items()}
    schedules = {}
    for name, spec in flights.items():
        unknown = set(spec) - FLIGHT_KEYS
        if unknown or "command" not in spec:
            raise SystemExit(f"flights.{name} must give command and may give "
                             f"{sorted(FLIGHT_KEYS - {'command'})} (got {sorted(spec)})")
        schedules[name] = make_schedule(command=str(spec["command"]),
                                        switch_to=spec.get("switch_to"),
                                        switch_at=spec.get("switch_at"))
    if cfg.gif is not None and cfg.gif not in flights:
        raise SystemExit(f"gif={cfg.gif!r} names no flight: choose one of {sorted(flights)} "
                         "or null")
    # the policy, once, with every command's program
    checkpoint = resolve_checkpoint(cfg.checkpoint)
    commands = [c for s in schedules.values() for c in s.commands]
    with without_lm_gradients():  # engine.dtype=auto: int8 on a CPU without bf16 units
        policy = load_trained_policy(checkpoint, commands=commands, progress=bool(cfg.progress))
    with staged_folder(out_dir, replaces=("report.md", "metrics.json", *flights)) as stage:
        rows = [fly_one(cfg, name, spec, schedules[name], policy, seed=cfg.seed + i,
                        out_dir=stage / name) for i, (name, spec) in enumerate(flights.items())]
        report = report_table(rows, checkpoint=checkpoint, wall_s=time.time() - t_start,
                              release=release_folder(cfg.checkpoint))
        write_text_atomic(stage / "report.md", report)
        write_json_atomic(stage / "metrics.json", {"flights": rows,
                                                   "wall_s": time.time() - t_start})
    log.info(report)
    emit_result({"report": str(out_dir / "report.md"), "flights": rows})


def fly_one(cfg: DictConfig, name: str, spec: dict, schedule, policy, *, seed: int,
            out_dir: Path) -> dict:
    """Fly one demo flight; write its metrics and headline figure; its report row."""
    n_agents = int(spec.get("n_agents", cfg.n_agents))
    duration = float(spec.get("duration", cfg.duration))
    settle = float(spec.get("settle_window", cfg.settle_window))
    env_config = dataclass_from_mapping(EnvConfig, {**OmegaConf.to_container(cfg.env),
                                                    "n_agents": n_agents, "batch_size": 1,
                                                    "seed": seed})
    t0 = time.time()
    rollout, per_fleet = fly_and_score(policy, env_config=env_config, schedule=schedule,
                                       duration=duration, settle_window=settle,
                                       progress=bool(cfg.progress))
    summary = summarise(per_fleet)
    last = schedule.commands[-1]
    stop = last.speed == 0
    right = (summary["mean_speed"] < STOP_SPEED if stop
             else summary["heading_error_deg"] <= MISREAD_DEG)
    row = {"flight": name, "klass": spec.get("klass"), "command": schedule.commands[0].text
           + (f" → {last.text} at {spec['switch_at']} s" if len(schedule.commands) > 1 else ""),
           "n_agents": n_agents, "duration": duration, "stop": stop, "read_right": bool(right),
           "heading_error_deg": summary["heading_error_deg"], "fragments": summary["fragments"],
           "mean_speed": summary["mean_speed"], "flight_s": round(time.time() - t0, 1)}
    write_json_atomic(out_dir / "metrics.json", {"summary": summary, "row": row,
                                                 "config": {**spec, "seed": seed}})
    traj = Trajectory.from_rollout(rollout, dt=env_config.dt, fleet=0)
    title = f"{policy.label}: \"{row['command']}\", N = {n_agents}"
    save_figure(headline_figure(traj, r_c=env_config.r_c, title=title), out_dir / "headline.png")
    if cfg.gif == name:
        flight_animation(traj, out_dir / "flight.gif", r_c=env_config.r_c, title=name, every=5,
                         progress=bool(cfg.progress))
    log.info(f"{name}: {row['command']!r}, N = {n_agents}: "
             + (f"{row['mean_speed']:.2f} m/s" if stop else f"{row['heading_error_deg']:.1f}° off")
             + f", {row['fragments']} fragment(s) ({row['flight_s']} s)")
    return row


def report_table(rows: list[dict], *, checkpoint: Path, wall_s: float,
                 release: Path | None) -> str:
    """The demo's markdown report: one row per flight, then the release's test figures."""
    lines = [f"# COMPASS demo: `{checkpoint}`", "",
             "| flight | class | command | N | heading error | fragments | speed | read right |",
             "| --- | --- | --- | --- | --- | --- | --- | --- |"]
    for r in rows:
        error = "stop" if r["stop"] else f"{r['heading_error_deg']:.1f}°"
        lines.append(f"| {r['flight']} | {r['klass']} | {r['command']} | {r['n_agents']} | "
                     f"{error} | {r['fragments']} | {r['mean_speed']:.2f} m/s | "
                     f"{'yes' if r['read_right'] else 'no'} |")
    lines += ["", f"{sum(r['read_right'] for r in rows)} of {len(rows)} flights read right "
              f"(within {MISREAD_DEG:g}°, or a stop below {STOP_SPEED:g} m/s); {wall_s:.0f} s "
              "in all."]
    if release is not None:
        manifest = json.loads((release / MANIFEST).read_text())
        m = manifest["metrics"]
        lines += ["", f"The release's own test flights ({m['flights']} flights, N = "
                  f"{m['n_agents']}, {manifest['hardware'].get('cpu')}, commit "
                  f"{str(manifest['commit'])[:7]}): median heading error "
                  f"{m['heading_error_deg']:.2f}°, {100 * m['misread_rate']:.0f} % of moving "
                  f"flights > 10° off, {100 * m['one_fragment_rate']:.0f} % one flock, "
                  f"fastest stop {m['stop_max_speed']:.3f} m/s."]
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    main()

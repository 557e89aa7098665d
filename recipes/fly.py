"""Fly a policy under a language command: metrics.json, headline.png, metrics as JSON.

    python recipes/fly.py command="head southeast"           # the released COMPASS weights
    python recipes/fly.py policy=expert n_agents=1024 command="go east" duration=30
    echo "everyone, bear east now" | python recipes/fly.py command_file=-
    python recipes/fly.py checkpoint=outputs/train/<run>/loop/checkpoints/last.pt command="head north"
    python recipes/fly.py policy=centralized_llm llm.base_url=http://127.0.0.1:8000/v1 llm.model=<id>

The last line of output is one JSON object with the flight's metrics (the median over
fleets when ``fleets > 1``).
"""

import json
from pathlib import Path

import hydra
from omegaconf import DictConfig, OmegaConf

from compass_rl.config import EnvConfig, dataclass_from_mapping
from compass_rl.expert import expert_config_from
from compass_rl.envs import make_env
from compass_rl.envs.builders import make_schedule
from compass_rl.errors import one_line_errors
from compass_rl.log import get_logger
from compass_rl.flight import (FlightSetup, earlier_flight, fly,
                               make_flight_policy, read_command, score_rollout, summarise)
from compass_rl.io import write_json_atomic, write_text_atomic
from compass_rl.llm_controller import LLMControllerConfig, LLMUnavailable, looks_like_a_key
from compass_rl.metrics import Trajectory
from compass_rl.plots import flight_animation, headline_figure, save_figure
from compass_rl.precision import keep_freed_memory
from compass_rl.release import resolve_checkpoint
from compass_rl.training import load_trained_policy


log = get_logger("compass_rl.fly")


@hydra.main(version_base="1.3", config_path="config/flight", config_name="fly")
@one_line_errors
def main(cfg: DictConfig) -> None:
    keep_freed_memory()
    # config (interpolations such as policy.r_c = ${env.r_c} resolved once, here)
    OmegaConf.resolve(cfg)
    if cfg.llm.api_key_env and looks_like_a_key(str(cfg.llm.api_key_env)):  # before recording it
        raise SystemExit("llm.api_key_env looks like an API key, not the name of an environment "
                         "variable (the value is not shown): pass the variable's name")
    out_dir = Path(cfg.out_dir)
    earlier = earlier_flight(out_dir)
    if earlier and not cfg.overwrite:
        raise SystemExit(f"out_dir={str(out_dir)!r} holds an earlier flight "
                         f"({', '.join(p.name for p in earlier)}): give another out_dir, or "
                         "overwrite=true to replace it")
    env_config = dataclass_from_mapping(EnvConfig, {
        **OmegaConf.to_container(cfg.env), "n_agents": cfg.n_agents, "batch_size": cfg.fleets,
        "seed": cfg.seed})
    expert_config = expert_config_from(OmegaConf.to_container(cfg.expert))
    schedule = make_schedule(command=read_command(cfg.command, cfg.command_file),
                             heading=cfg.heading, speed=cfg.speed, switch_to=cfg.switch_to,
                             switch_at=cfg.switch_at)
    command = schedule.commands[0]
    # the config as flown: the command read from command_file, the heading in [0, 360)
    flown = {**OmegaConf.to_container(cfg), "command": command.text,
             "heading": None if cfg.heading is None else command.heading}
    # env and policy
    env = make_env(config=env_config, schedule=schedule)
    compass = cfg.policy == "compass"
    if compass:
        policy = load_trained_policy(resolve_checkpoint(cfg.checkpoint),
                                     commands=list(schedule.commands),
                                     progress=bool(cfg.progress), engine_dtype=cfg.engine_dtype,
                                     compute_dtype=cfg.compute_dtype)
    else:
        llm_config = (dataclass_from_mapping(LLMControllerConfig, OmegaConf.to_container(cfg.llm))
                      if cfg.policy == "centralized_llm" else None)
        policy = make_flight_policy(str(cfg.policy), FlightSetup(
            env_config=env_config, expert_config=expert_config, schedule=schedule,
            llm_config=llm_config))
    name = policy.label if compass else str(cfg.policy)
    for path in earlier:  # overwrite=true: the new flight replaces every file of the old one
        path.unlink()
    # flight and evaluation
    try:
        rollout = fly(env, policy, duration=float(cfg.duration), progress=bool(cfg.progress))
    except LLMUnavailable as err:  # report what was flown so far, then stop cleanly
        write_llm_records(policy, out_dir)
        write_json_atomic(out_dir / "metrics.json", {"error": str(err), "llm": policy.report()})
        env.close()
        raise SystemExit(f"flight stopped: {err}") from None
    per_fleet = score_rollout(rollout, env_config=env_config, settle_window=float(cfg.settle_window))
    summary = {"policy": name, "command": command.text, **summarise(per_fleet)}
    extra = {}
    if hasattr(policy, "report"):  # the LLM controller: retries, failures, latency, tokens
        extra["llm"] = policy.report()
        summary |= {f"llm_{k}": v for k, v in extra["llm"].items()}
        write_llm_records(policy, out_dir)
    write_json_atomic(out_dir / "metrics.json", {"summary": summary, "per_fleet": per_fleet,
                                                 "config": flown, **extra})
    traj = Trajectory.from_rollout(rollout, dt=env_config.dt, fleet=0)
    save_figure(headline_figure(traj, r_c=env_config.r_c,
                                title=f"{name}: \"{command.text}\", N = {env_config.n_agents}"),
                out_dir / "headline.png")
    if cfg.animate:
        flight_animation(traj, out_dir / "flight.gif", r_c=env_config.r_c,
                         title=f"{name}: \"{command.text}\"")
    # shutdown
    env.close()
    log.info(f"wrote {out_dir / 'metrics.json'} and {out_dir / 'headline.png'}"
             + (f" and {out_dir / 'flight.gif'}" if cfg.animate else ""))
    print(json.dumps(summary))


def write_llm_records(policy, out_dir: Path) -> None:
    """The LLM controller's per-query records as ``llm_queries.csv``."""
    records = getattr(policy, "records", None)
    if not records:
        return
    columns = list(records[0])
    lines = [",".join(columns)] + [",".join(str(r[c]) for c in columns) for r in records]
    write_text_atomic(out_dir / "llm_queries.csv", "\n".join(lines) + "\n")


if __name__ == "__main__":
    main()

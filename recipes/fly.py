"""Fly a policy under a language command: metrics.json, headline.png, metrics as JSON.

    python recipes/fly.py policy=expert n_agents=1024 command="go east" duration=30
    python recipes/fly.py checkpoint=outputs/train/<run>/checkpoints/last.pt command="head north"

The last line of output is one JSON object with the flight's metrics (the median over
fleets when ``fleets > 1``).
"""

import json
import sys
from pathlib import Path

import hydra
from omegaconf import DictConfig, OmegaConf

from compass_rl.config import EnvConfig, ExpertConfig
from compass_rl.envs import make_env
from compass_rl.envs.builders import make_schedule
from compass_rl.flight import (dataclass_from_mapping, fly, make_flight_policy, score_rollout,
                               summarise)
from compass_rl.io import write_json_atomic
from compass_rl.metrics import Trajectory
from compass_rl.plots import headline_figure, save_figure
from compass_rl.training import load_trained_policy


@hydra.main(version_base="1.3", config_path="config/flight", config_name="fly")
def main(cfg: DictConfig) -> None:
    # config
    env_config = dataclass_from_mapping(EnvConfig, {
        **OmegaConf.to_container(cfg.env), "n_agents": cfg.n_agents, "batch_size": cfg.fleets,
        "seed": cfg.seed})
    expert_config = dataclass_from_mapping(ExpertConfig, OmegaConf.to_container(cfg.expert))
    schedule = make_schedule(command=str(cfg.command), heading=cfg.heading, speed=cfg.speed,
                             switch_to=cfg.switch_to, switch_at=cfg.switch_at)
    out_dir = Path(cfg.out_dir)
    # env and policy
    env = make_env(config=env_config, schedule=schedule)
    if cfg.checkpoint:
        policy = load_trained_policy(cfg.checkpoint, commands=list(schedule.commands),
                                     progress=bool(cfg.progress))
    else:
        policy = make_flight_policy(str(cfg.policy), expert_config=expert_config,
                                    env_config=env_config)
    name = policy.label if cfg.checkpoint else str(cfg.policy)
    # flight and evaluation
    rollout = fly(env, policy, duration=float(cfg.duration), progress=bool(cfg.progress))
    per_fleet = score_rollout(rollout, env_config=env_config, settle_window=float(cfg.settle_window))
    summary = {"policy": name, "command": str(cfg.command), **summarise(per_fleet)}
    write_json_atomic(out_dir / "metrics.json", {"summary": summary, "per_fleet": per_fleet,
                                                 "config": OmegaConf.to_container(cfg)})
    traj = Trajectory.from_rollout(rollout, dt=env_config.dt, fleet=0)
    save_figure(headline_figure(traj, r_c=env_config.r_c,
                                title=f"{name}: \"{cfg.command}\", N = {env_config.n_agents}"),
                out_dir / "headline.png")
    # shutdown
    env.close()
    print(f"wrote {out_dir / 'metrics.json'} and {out_dir / 'headline.png'}", file=sys.stderr)
    print(json.dumps(summary))


if __name__ == "__main__":
    main()

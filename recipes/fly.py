"""Fly a policy under a language command: metrics.json, headline.png, metrics as JSON.

    python recipes/fly.py policy=expert n_agents=1024 command="go east" duration=30
    python recipes/fly.py checkpoint=outputs/train/<run>/checkpoints/last.pt command="head north"
    python recipes/fly.py policy=centralized_llm llm.base_url=http://127.0.0.1:8000/v1 llm.model=<id>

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
from compass_rl.flight import (FlightSetup, dataclass_from_mapping, fly, make_flight_policy,
                               score_rollout, summarise)
from compass_rl.io import write_json_atomic, write_text_atomic
from compass_rl.llm_controller import LLMControllerConfig, LLMUnavailable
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
                                     progress=bool(cfg.progress), engine_dtype=cfg.engine_dtype,
                                     compute_dtype=cfg.compute_dtype)
    else:
        llm_config = (dataclass_from_mapping(LLMControllerConfig, OmegaConf.to_container(cfg.llm))
                      if cfg.policy == "centralized_llm" else None)
        policy = make_flight_policy(str(cfg.policy), FlightSetup(
            env_config=env_config, expert_config=expert_config, schedule=schedule,
            llm_config=llm_config))
    name = policy.label if cfg.checkpoint else str(cfg.policy)
    # flight and evaluation
    try:
        rollout = fly(env, policy, duration=float(cfg.duration), progress=bool(cfg.progress))
    except LLMUnavailable as err:  # report what was flown so far, then stop cleanly
        write_llm_records(policy, out_dir)
        write_json_atomic(out_dir / "metrics.json", {"error": str(err), "llm": policy.report()})
        env.close()
        raise SystemExit(f"flight stopped: {err}") from None
    per_fleet = score_rollout(rollout, env_config=env_config, settle_window=float(cfg.settle_window))
    summary = {"policy": name, "command": str(cfg.command), **summarise(per_fleet)}
    extra = {}
    if hasattr(policy, "report"):  # the LLM controller: retries, failures, latency, tokens
        extra["llm"] = policy.report()
        summary |= {f"llm_{k}": v for k, v in extra["llm"].items()}
        write_llm_records(policy, out_dir)
    write_json_atomic(out_dir / "metrics.json", {"summary": summary, "per_fleet": per_fleet,
                                                 "config": OmegaConf.to_container(cfg), **extra})
    traj = Trajectory.from_rollout(rollout, dt=env_config.dt, fleet=0)
    save_figure(headline_figure(traj, r_c=env_config.r_c,
                                title=f"{name}: \"{cfg.command}\", N = {env_config.n_agents}"),
                out_dir / "headline.png")
    # shutdown
    env.close()
    print(f"wrote {out_dir / 'metrics.json'} and {out_dir / 'headline.png'}", file=sys.stderr)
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

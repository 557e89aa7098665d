"""Fly a policy under a language command: metrics.json, headline.png, metrics as JSON.

    python recipes/fly.py command="head southeast"           # the released COMPASS weights
    python recipes/fly.py policy=expert n_agents=1024 command="go east" duration=30
    echo "everyone, bear east now" | python recipes/fly.py command_file=-
    python recipes/fly.py checkpoint=outputs/train/<run>/loop/checkpoints/last.pt command="head north"
    python recipes/fly.py policy=centralized_llm llm.base_url=http://127.0.0.1:8000/v1 llm.model=<id>

The last line of output is one JSON object with the flight's metrics (the median over
fleets when ``fleets > 1``); everything else goes to stderr, so ``| tail -1`` (or the
whole of stdout) is that JSON. The flight is written into a staging folder that replaces
the files of ``out_dir`` once every file is written: a failed, refused or killed flight
leaves an earlier one as it was, and a refused one creates no folder.
"""

if __name__ == "__main__":  # --help and misspelt keys are answered before torch is imported
    from compass_rl.cli import preflight
    from compass_rl.inputs import check_flight_memory, check_flight_settings

    preflight(__file__, "config/flight", "fly", checks=(check_flight_settings, check_flight_memory))

from pathlib import Path

import hydra
from omegaconf import DictConfig, OmegaConf

from compass_rl.cli import emit_result, run_folder
from compass_rl.config import EnvConfig, dataclass_from_mapping
from compass_rl.expert import expert_config_from
from compass_rl.envs import make_env
from compass_rl.envs.builders import make_schedule
from compass_rl.errors import one_line_errors
from compass_rl.log import get_logger
from compass_rl.modules.gate import NOT_UNDERSTOOD
from compass_rl.evaluation.flight import (FLIGHT_FILES, FlightSetup, earlier_flight, fly, make_flight_policy,
                               policy_bytes_per_robot, read_command, score_rollout, set_gate,
                               summarise)
from compass_rl.inputs import check_flight_memory, check_flight_settings
from compass_rl.io import staged_folder, write_json_atomic, write_text_atomic
from compass_rl.evaluation.llm_controller import LLMControllerConfig, LLMUnavailable, looks_like_a_key
from compass_rl.evaluation.metrics import Trajectory
from compass_rl.evaluation.plots import flight_animation, headline_figure, save_figure
from compass_rl.precision import keep_freed_memory, without_lm_gradients
from compass_rl.release import resolve_checkpoint
from compass_rl.policies import load_trained_policy


log = get_logger("compass_rl.fly")


@hydra.main(version_base="1.3", config_path="config/flight", config_name="fly")
@one_line_errors
def main(cfg: DictConfig) -> None:
    keep_freed_memory()
    # config (interpolations such as backbone.r_c = ${env.r_c} resolved once, here)
    OmegaConf.resolve(cfg)
    if cfg.llm.api_key_env and looks_like_a_key(str(cfg.llm.api_key_env)):  # before recording it
        raise SystemExit("llm.api_key_env looks like an API key, not the name of an environment "
                         "variable (the value is not shown): pass the variable's name")
    check_flight_settings(cfg)
    out_dir = run_folder(cfg.out_dir)  # -m: each job in out_dir/<job number>
    earlier = earlier_flight(out_dir)
    if earlier and not cfg.overwrite:
        raise SystemExit(f"out_dir={str(out_dir)!r} holds an earlier flight "
                         f"({', '.join(p.name for p in earlier)}): give another out_dir, or "
                         "overwrite=true to replace it")
    env_config = dataclass_from_mapping(EnvConfig, {
        **OmegaConf.to_container(cfg.env), "n_agents": cfg.n_agents, "batch_size": cfg.fleets,
        "seed": cfg.seed})
    check_flight_memory(cfg)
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
        with without_lm_gradients():  # engine.dtype=auto: int8 on a CPU without bf16 units
            policy = load_trained_policy(resolve_checkpoint(cfg.checkpoint),
                                         commands=list(schedule.commands),
                                         progress=bool(cfg.progress),
                                         engine_dtype=cfg.engine_dtype,
                                         compute_dtype=cfg.compute_dtype)
        check_flight_memory(cfg, per_robot=policy_bytes_per_robot(policy))
        flown["min_confidence"] = set_gate(policy, cfg.min_confidence)
    else:
        llm_config = (dataclass_from_mapping(LLMControllerConfig, OmegaConf.to_container(cfg.llm))
                      if cfg.policy == "centralized_llm" else None)
        policy = make_flight_policy(str(cfg.policy), FlightSetup(
            env_config=env_config, expert_config=expert_config, schedule=schedule,
            llm_config=llm_config))
    name = policy.label if compass else str(cfg.policy)
    # flight and evaluation, into a staging folder that replaces the old flight's files
    with staged_folder(out_dir, replaces=FLIGHT_FILES) as stage:
        try:
            rollout = fly(env, policy, duration=float(cfg.duration), progress=bool(cfg.progress))
        except LLMUnavailable as err:  # what was flown so far is the result: kept
            stopped = f"flight stopped: {err}"
            write_llm_records(policy, stage)
            write_json_atomic(stage / "metrics.json", {"error": str(err), "llm": policy.report()})
        else:
            stopped = None
            summary = write_flight(cfg, rollout, policy, stage, env_config=env_config,
                                   name=name, command=command, flown=flown)
    # shutdown
    env.close()
    if stopped:
        raise SystemExit(stopped)
    log.info(f"wrote {out_dir / 'metrics.json'} and {out_dir / 'headline.png'}"
             + (f" and {out_dir / 'flight.gif'}" if cfg.animate else ""))
    emit_result(summary)


def write_flight(cfg: DictConfig, rollout, policy, folder: Path, *, env_config: EnvConfig,
                 name: str, command, flown: dict) -> dict:
    """Score the rollout and write ``metrics.json``, ``headline.png`` (and ``flight.gif``)
    into ``folder``; the summary."""
    per_fleet = score_rollout(rollout, env_config=env_config,
                              settle_window=float(cfg.settle_window))
    summary = {"policy": name, "command": command.text, **summarise(per_fleet)}
    if summary.get("held_share"):
        log.warning(f"{NOT_UNDERSTOOD} (confidence {summary['confidence']:.2f} < "
                    f"min_confidence {flown['min_confidence']:g}): the fleet held position")
    extra = {}
    if hasattr(policy, "report"):  # the LLM controller: retries, failures, latency, tokens
        extra["llm"] = policy.report()
        summary |= {f"llm_{k}": v for k, v in extra["llm"].items()}
        write_llm_records(policy, folder)
    write_json_atomic(folder / "metrics.json", {"summary": summary, "per_fleet": per_fleet,
                                                "config": flown, **extra})
    traj = Trajectory.from_rollout(rollout, dt=env_config.dt, fleet=0)
    save_figure(headline_figure(traj, r_c=env_config.r_c,
                                title=f"{name}: \"{command.text}\", N = {env_config.n_agents}"),
                folder / "headline.png")
    if cfg.animate:
        flight_animation(traj, folder / "flight.gif", r_c=env_config.r_c,
                         title=f"{name}: \"{command.text}\"", progress=bool(cfg.progress))
    return summary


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

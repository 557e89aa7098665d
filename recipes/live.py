"""Steer a fleet from a browser, in real time: a page on 127.0.0.1 with the fleet drawn at
the control rate, a command box, readouts and controls (docs/live.md).

    python recipes/live.py policy=expert n_agents=256
    python recipes/live.py n_agents=256                   # the released COMPASS weights
    python recipes/live.py checkpoint=outputs/train/<run>/loop/checkpoints/last.pt

It prints the page's address, with the run's token, to stderr
(``live: http://127.0.0.1:8765/?token=...``) and serves until interrupted; with
``duration=<s>`` it stops after that many wall seconds and prints the flight's rates as one
JSON object, the only line on stdout (everything else goes to stderr).
"""

if __name__ == "__main__":  # --help and misspelt keys are answered before torch is imported
    from functools import partial

    from compass_rl.cli import preflight
    from compass_rl.inputs import check_flight_settings

    preflight(__file__, "config/flight", "live",
              checks=(partial(check_flight_settings, served=True),))

import signal
import sys

import hydra
from omegaconf import DictConfig, OmegaConf

from compass_rl.cli import emit_result
from compass_rl.config import CommandSchedule, EnvConfig, dataclass_from_mapping
from compass_rl.envs import make_env
from compass_rl.envs.builders import make_schedule
from compass_rl.errors import one_line_errors
from compass_rl.expert import expert_config_from
from compass_rl.evaluation.flight import FlightSetup, make_flight_policy, read_command, set_gate
from compass_rl.inputs import check_flight_memory, check_flight_settings
from compass_rl.live import LiveSession
from compass_rl.live.programs import bank_for_checkpoint
from compass_rl.live.session import RATES
from compass_rl.live.server import (bind, check_host, check_origins, check_port, check_token,
                                     guard_for, serve)
from compass_rl.policies import load_trained_policy
from compass_rl.precision import keep_freed_memory, without_lm_gradients
from compass_rl.release import resolve_checkpoint


@hydra.main(version_base="1.3", config_path="config/flight", config_name="live")
@one_line_errors
def main(cfg: DictConfig) -> None:
    keep_freed_memory()
    # config (interpolations such as expert.local_radius = ${env.r_c} resolved once, here)
    OmegaConf.resolve(cfg)
    warning = check_host(str(cfg.host), bool(cfg.allow_remote))
    port = check_port(cfg.port)
    allowed_origins = check_origins(OmegaConf.to_container(cfg.allowed_origins)
                                    if OmegaConf.is_list(cfg.allowed_origins)
                                    else cfg.allowed_origins)
    token = check_token(cfg.token)
    check_flight_settings(cfg, served=True)
    check_flight_memory(cfg, stored=False)
    if not (isinstance(cfg.rate, (int, float)) and float(cfg.rate) > 0):
        raise SystemExit(f"rate={cfg.rate!r} is invalid: give a multiplier > 0 "
                         f"({RATES[0]:g} to {RATES[1]:g}; the page changes it)")
    env_config = dataclass_from_mapping(EnvConfig, {
        **OmegaConf.to_container(cfg.env), "n_agents": cfg.n_agents, "batch_size": 1,
        "seed": cfg.seed})
    expert_config = expert_config_from(OmegaConf.to_container(cfg.expert))
    command = make_schedule(command=read_command(cfg.command, None),
                            heading=cfg.heading).commands[0]
    schedule = CommandSchedule.constant(command)
    sock = bind(str(cfg.host), port)  # a taken port stops it before any loading
    try:
        guard = guard_for([str(cfg.host), sock.getsockname()[0]], sock.getsockname()[1],
                          allowed_origins=allowed_origins, token=token)
        # policy and env
        programs = None
        if cfg.policy == "compass":
            checkpoint = resolve_checkpoint(cfg.checkpoint)
            with without_lm_gradients():  # engine.dtype=auto: int8 on a CPU without bf16 units
                policy = load_trained_policy(checkpoint, commands=[command],
                                             progress=bool(cfg.progress),
                                             engine_dtype=cfg.engine_dtype,
                                             compute_dtype=cfg.compute_dtype)
            set_gate(policy, cfg.min_confidence)
            programs = bank_for_checkpoint(policy, checkpoint, command)
            label = policy.label
        else:
            if cfg.policy != "expert":
                raise SystemExit(f"policy={cfg.policy!r} cannot fly live: give policy=compass "
                                 "or policy=expert (fly.py flies the centralised LLM)")
            policy = make_flight_policy("expert", FlightSetup(
                env_config=env_config, expert_config=expert_config, schedule=schedule))
            label = "expert"
        env = make_env(config=env_config, schedule=schedule)
        env.set_seed(env_config.seed)
        session = LiveSession(env=env, policy=policy, command=command, programs=programs,
                              label=label, seed=int(cfg.seed))
        session.set_rate(float(cfg.rate))
        # the flight, served
        if warning:
            print(warning, file=sys.stderr)
        session.start()
        signal.signal(signal.SIGTERM, _interrupt)  # SIGTERM stops it as Ctrl-C does
        try:
            serve(session, sock, guard,
                  duration=None if cfg.duration is None else float(cfg.duration))
        except KeyboardInterrupt:
            print("live: stopped", file=sys.stderr)
        finally:
            session.stop()
            env.close()
    finally:
        sock.close()
    if cfg.duration is not None:
        emit_result(session.summary())


def _interrupt(signum, frame):
    raise KeyboardInterrupt


if __name__ == "__main__":
    main()

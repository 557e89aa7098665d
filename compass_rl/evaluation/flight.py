"""Flying a policy in the env and scoring the flight; the policy registry of ``fly.py``."""

from __future__ import annotations

import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np
import torch
from tensordict.nn import TensorDictModuleBase
from torchrl.envs.utils import step_mdp
from tqdm.auto import tqdm

from compass_rl import keys
from compass_rl.config import CommandSchedule, EnvConfig, ExpertConfig
from compass_rl.envs import make_env
from compass_rl.errors import ConfigError
from compass_rl.expert import CentralizedExpert
from compass_rl.evaluation.llm_controller import CentralizedLLMController, LLMControllerConfig
from compass_rl.evaluation.metrics import Trajectory, flock_metrics
from compass_rl.modules.gate import MIN_CONFIDENCE, check_min_confidence
from compass_rl.precision import reuse_weight_casts


def make_expert(*, config: ExpertConfig, env_config: EnvConfig, relabel: bool = False
                ) -> CentralizedExpert:
    """The expert for an env: same ``a_max``, same neighbour search.

    Args:
        config: gains.
        env_config: the env it flies in.
        relabel: write ``("agents", "expert_action")`` instead of the executed action.
    """
    return CentralizedExpert(config=config, a_max=env_config.a_max, sparse=env_config.use_sparse,
                             out_key=keys.EXPERT_ACTION if relabel else keys.ACTION)


@dataclass(frozen=True, kw_only=True)
class FlightSetup:
    """What a flight policy may be built from.

    Attributes:
        env_config: the env it flies in.
        expert_config: the expert's gains.
        schedule: the commands flown.
        llm_config: the centralised LLM controller's settings (``None``: not configured).
    """

    env_config: EnvConfig
    expert_config: ExpertConfig
    schedule: CommandSchedule
    llm_config: LLMControllerConfig | None = None


def _expert(setup: FlightSetup) -> TensorDictModuleBase:
    return make_expert(config=setup.expert_config, env_config=setup.env_config)


def _centralized_llm(setup: FlightSetup) -> TensorDictModuleBase:
    if setup.llm_config is None:
        raise ValueError("policy=centralized_llm needs the llm settings (llm.base_url, "
                         "llm.model, ...)")
    tokenizer = None
    if setup.llm_config.tokenizer:
        from transformers import AutoTokenizer

        tokenizer = AutoTokenizer.from_pretrained(setup.llm_config.tokenizer)
    c = setup.env_config
    return CentralizedLLMController(config=setup.llm_config, schedule=setup.schedule,
                                    n_agents=c.n_agents, a_max=c.a_max, dt=c.dt,
                                    tokenizer=tokenizer)


#: Policies ``fly.py`` flies by name (trained ones come from ``checkpoint=``):
#: name -> builder(setup).
POLICY_BUILDERS: dict[str, Callable[[FlightSetup], TensorDictModuleBase]] = {
    "expert": _expert,
    "centralized_llm": _centralized_llm,
}


def make_flight_policy(name: str, setup: FlightSetup) -> TensorDictModuleBase:
    """Build a registered flight policy by name.

    Raises:
        ValueError: unknown name (the message lists the registered ones).
    """
    if name not in POLICY_BUILDERS:
        raise ValueError(f"policy={name!r} is unknown: choose one of {sorted(POLICY_BUILDERS)} "
                         "or fly a trained checkpoint with checkpoint=<path>")
    return POLICY_BUILDERS[name](setup)


def fly(env, policy, *, duration: float, progress: bool = False):
    """Roll ``policy`` out in ``env`` for ``duration`` seconds from a fresh reset.

    Like torchrl's ``env.rollout`` (each step's state with its ``next``), but the policy's
    recurrent state (the ``"recurrent"`` group: z, f and π of every robot) is carried from
    step to step without being stored, which keeps a 1024-robot flight's rollout to the
    physical state (1.7 GB less at N = 1024 for 30 s). Fleets are never reset mid-flight.

    Returns:
        The rollout tensordict ``[B, T]``.
    """
    steps = int(round(duration / env.config.dt))
    if steps < 1:
        raise ValueError(f"duration={duration!r} is invalid: fly for at least one step "
                         f"({env.config.dt} s)")
    records = []
    with torch.no_grad(), reuse_weight_casts():
        td = env.reset()
        for _ in tqdm(range(steps), desc="flying", unit="step", disable=not progress):
            td = env.step(policy(td))
            records.append(td.exclude(keys.RECURRENT))
            td = step_mdp(td, keep_other=True, reward_keys=env.reward_keys,
                          done_keys=env.done_keys, action_keys=env.action_keys)
    return torch.stack(records, dim=1)


def fly_and_score(policy, *, env_config: EnvConfig, schedule, duration: float,
                  settle_window: float, progress: bool = False):
    """Fly ``policy`` in a fresh env from the seeded initial conditions of ``env_config``
    (fleet ``b`` starts from seed ``(seed, b)`` whatever the policy) and score every fleet.

    Args:
        schedule: one :class:`CommandSchedule` for every fleet, or one per fleet.

    Returns:
        ``(rollout, per-fleet metrics)``.
    """
    env = make_env(config=env_config, schedule=schedule)
    env.set_seed(env_config.seed)
    try:
        rollout = fly(env, policy, duration=duration, progress=progress)
    finally:
        env.close()
    return rollout, score_rollout(rollout, env_config=env_config, settle_window=settle_window)


def score_rollout(rollout, *, env_config: EnvConfig, settle_window: float) -> list[dict]:
    """:func:`flock_metrics` of every fleet of a rollout, with :func:`reading_metrics`."""
    return [flock_metrics(Trajectory.from_rollout(rollout, dt=env_config.dt, fleet=b),
                          r_c=env_config.r_c, settle_window=settle_window)
            | reading_metrics(rollout, b)
            for b in range(rollout.shape[0])]


def set_gate(policy, min_confidence: float | None) -> float:
    """Arm the confidence gate of a trained ``policy`` (:mod:`compass_rl.modules.gate`) at
    ``min_confidence``; ``None``: :data:`~compass_rl.modules.gate.MIN_CONFIDENCE` where the
    policy reads its confidence, else off. Returns the threshold armed (0: off)."""
    reads = getattr(policy, "reads_confidence", False)
    if min_confidence is None:
        min_confidence = MIN_CONFIDENCE if reads else 0.0
    min_confidence = check_min_confidence(min_confidence)
    if min_confidence and not reads:
        raise ConfigError(f"min_confidence={min_confidence:g} needs a policy that reads its "
                          "confidence (a language or loop checkpoint with an anchor reader): "
                          "set min_confidence=0")
    if hasattr(policy, "min_confidence"):
        policy.min_confidence = min_confidence
    return min_confidence


def reading_metrics(rollout, fleet: int) -> dict:
    """How sure fleet ``fleet``'s robots were of their command (a policy that reads it with
    an anchor reader; else nothing): ``confidence``, the robots' mean at the first control
    step (the reading of the command itself, what the gate decides on), its lowest robot
    ``confidence_min``, the robots' mean over the flight ``confidence_mean``, and, with the
    gate on, ``held_share``, the share of robots holding at the end."""
    names = rollout.keys(include_nested=True)
    if keys.CONFIDENCE not in names:
        return {}
    c = rollout.get(keys.CONFIDENCE)[fleet, ..., 0].float()  # [T, N]
    out = {"confidence": float(c[0].mean()), "confidence_min": float(c[0].min()),
           "confidence_mean": float(c.mean())}
    if keys.HELD in names:
        out["held_share"] = float(rollout.get(keys.HELD)[fleet, -1, :, 0].float().mean())
    return out


def summarise(per_fleet: list[dict]) -> dict:
    """One flat dict over fleets: the median of every numeric metric (``None`` kept)."""
    out = {}
    for key in per_fleet[0]:
        values = [m[key] for m in per_fleet]
        if any(v is None for v in values):
            out[key] = None
        else:
            median = float(np.median(values))
            out[key] = int(median) if isinstance(values[0], int) and median.is_integer() else median
    return out


#: The files ``fly.py`` writes into its ``out_dir``; any of them marks a flight already there.
FLIGHT_FILES = ("metrics.json", "headline.png", "flight.gif", "llm_queries.csv")


def read_command(command: str, command_file: str | None) -> str:
    """The operator command: the text of ``command_file`` when one is given, else ``command``.

    A file takes any text, commas and quotes included (hydra's override parser reads a bare
    comma as a sweep); its line breaks and runs of spaces become single spaces.

    Args:
        command: the command as given on the command line.
        command_file: a text file holding the command, ``"-"`` for stdin, or ``None``.

    Raises:
        ValueError: the file does not exist or holds no text.
    """
    if command_file is None:
        return str(command)
    if command_file == "-":
        raw, name = sys.stdin.buffer.read(), "stdin"
    elif Path(command_file).is_file():
        raw, name = Path(command_file).read_bytes(), repr(command_file)
    else:
        raise ValueError(f"command_file={command_file!r} is not a file: give the path of a text "
                         "file holding the command, or - to read it from stdin")
    try:
        text = " ".join(raw.decode("utf-8").split())
    except UnicodeDecodeError as err:
        raise ConfigError(f"command_file {name} is not UTF-8 text (byte {err.start} is "
                          f"0x{raw[err.start]:02x}): give a text file holding the command"
                          ) from None
    if not text:
        raise ValueError(f"command_file={command_file!r} holds no text: write the command into it")
    return text


def policy_bytes_per_robot(policy) -> int:
    """What a COMPASS policy holds per robot in flight: its recurrent state (z, f and pi) and
    the backbone's activations, about 16 vectors of the LM's width in float32."""
    reasoner = getattr(policy, "reasoner", None)
    return 0 if reasoner is None else 16 * 4 * int(reasoner.engine.hidden_size)


def earlier_flight(out_dir: Path) -> list[Path]:
    """The files of an earlier flight in ``out_dir`` (:data:`FLIGHT_FILES` that exist)."""
    return [out_dir / name for name in FLIGHT_FILES if (out_dir / name).exists()]

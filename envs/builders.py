"""``make_env``: the env from plain config values (yaml / hydra / Python)."""

from __future__ import annotations

from compass_rl.config import Command, CommandSchedule, EnvConfig
from compass_rl.envs.flocking import LanguageFlockingEnv


def make_schedule(*, command: str, heading: float | None = None, speed: float | None = None,
                  switch_to: str | None = None, switch_at: float | None = None,
                  switch_heading: float | None = None) -> CommandSchedule:
    """A schedule of one command, optionally switching to a second one at ``switch_at``.

    Args:
        command: operator text, looked up for its heading unless ``heading`` is given.
        heading: ground-truth heading in degrees for free text.
        speed: target speed override (m/s).
        switch_to: optional second command, e.g. ``"stop"``.
        switch_at: time in seconds at which ``switch_to`` starts (required with it).
        switch_heading: heading of ``switch_to`` when it is free text.

    Raises:
        ValueError: unknown command without a heading, or a switch without a time.
    """
    first = Command.from_text(command, heading=heading, speed=speed)
    if switch_to is None:
        return CommandSchedule.constant(first)
    if switch_at is None or not switch_at > 0:
        raise ValueError(f"switch_at={switch_at!r} is invalid: give the time in seconds (> 0) at "
                         f"which {switch_to!r} takes over")
    second = Command.from_text(switch_to, heading=switch_heading)
    return CommandSchedule(commands=(first, second), starts=(0.0, float(switch_at)))


def make_env(*, config: EnvConfig, schedule) -> LanguageFlockingEnv:
    """The native vectorised env (the default backend); ``schedule`` is one
    :class:`CommandSchedule` or one per fleet."""
    return LanguageFlockingEnv(config=config, schedule=schedule)

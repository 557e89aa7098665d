"""Checks of the recipes' plain settings, each refused in one line naming the key and what
to give, before any work starts: whole counts, finite durations, seeds, ports, and a memory
estimate for the fleets a command asks for."""

from __future__ import annotations

import math
import os

from compass_rl.errors import ConfigError

#: Seeds are 32-bit (numpy's generators take no more).
SEED_RANGE = (0, 2 ** 32 - 1)
#: Bytes one robot's step of a flight holds: the rollout record (116 B) twice while it is
#: stacked, and the neighbour search and scoring around it (measured with the expert,
#: N = 16k-131k).
FLIGHT_BYTES_PER_ROBOT_STEP = 250
#: Bytes one robot holds whatever the flight's length (neighbour cells, actions, metrics).
FLIGHT_BYTES_PER_ROBOT = 4096
#: Share of the available memory a command may ask for.
MEMORY_SHARE = 0.8


def whole(value, key: str, *, low: int = 1, high: int | None = None) -> int:
    """``value`` as a whole number in ``[low, high]``.

    Raises:
        ConfigError: a bool, a fraction, text, or out of range.
    """
    ok = isinstance(value, int) and not isinstance(value, bool)
    if isinstance(value, float) and math.isfinite(value) and value.is_integer():
        ok, value = True, int(value)
    if not ok or value < low or (high is not None and value > high):
        span = f"from {low}" if high is None else f"in {low}..{high}"
        raise ConfigError(f"{key}={value!r} is invalid: give a whole number {span}")
    return value


def finite(value, key: str, *, above: float | None = None, at_least: float | None = None,
           at_most: float | None = None, unit: str = "", none_ok: bool = False) -> float | None:
    """``value`` as a finite number within the bounds given (``None`` kept if ``none_ok``).

    Raises:
        ConfigError: a bool, text, NaN, an infinity (``1e309`` reads as one) or out of range.
    """
    if value is None and none_ok:
        return None
    number = isinstance(value, (int, float)) and not isinstance(value, bool)
    bounds = [f"> {above:g}" if above is not None else "",
              f">= {at_least:g}" if at_least is not None else "",
              f"<= {at_most:g}" if at_most is not None else ""]
    want = " and ".join(b for b in bounds if b)
    if (not number or not math.isfinite(value) or (above is not None and value <= above)
            or (at_least is not None and value < at_least)
            or (at_most is not None and value > at_most)):
        raise ConfigError(f"{key}={value!r} is invalid: give a finite number"
                          + (f" {want}" if want else "") + (f" [{unit}]" if unit else "")
                          + (", or null" if none_ok else ""))
    return float(value)


def seed(value, key: str = "seed") -> int:
    """A seed: a whole number in :data:`SEED_RANGE`."""
    return whole(value, key, low=SEED_RANGE[0], high=SEED_RANGE[1])


def available_bytes() -> int:
    """Memory this process may still take: ``MemAvailable`` (Linux), else free pages."""
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    return os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")


def flight_bytes(n_agents: int, fleets: int, steps: int, *, per_robot: int = 0) -> int:
    """Estimated peak bytes of flying ``fleets`` fleets of ``n_agents`` robots for ``steps``
    control steps; ``per_robot``: what the policy holds per robot (its recurrent state and
    activations)."""
    return n_agents * fleets * (steps * FLIGHT_BYTES_PER_ROBOT_STEP + FLIGHT_BYTES_PER_ROBOT
                                + per_robot)


def check_memory(need: int, what: str, *, fix: str) -> None:
    """Refuse ``what`` when its estimated ``need`` exceeds :data:`MEMORY_SHARE` of the
    available memory.

    Raises:
        ConfigError: the estimate, the memory available and ``fix`` in one line.
    """
    have = available_bytes()
    if need > MEMORY_SHARE * have:
        raise ConfigError(f"{what} needs about {_gib(need)} of memory and "
                          f"{_gib(have)} is available: {fix}")


def check_flight_settings(cfg, *, served: bool = False) -> None:
    """Refuse a flight recipe's setting before any work: whole counts, finite durations, a
    settling window within the flight, a seed, a speed and a switch time that can be flown.

    Args:
        served: the live page's settings (``duration: null`` serves until interrupted).

    Raises:
        ConfigError: one line naming the key and what to give.
    """
    get = cfg.get
    for key in ("n_agents", "fleets"):
        if key in cfg:
            whole(get(key), key)
    if "seed" in cfg:
        seed(get("seed"))
    duration = finite(get("duration"), "duration", above=0, unit="s",
                      none_ok=served) if "duration" in cfg else None
    if "settle_window" in cfg:
        finite(get("settle_window"), "settle_window", above=0, unit="s")  # capped at the flight
    if "speed" in cfg:
        finite(get("speed"), "speed", at_least=0, unit="m/s", none_ok=True)
    if "heading" in cfg:
        finite(get("heading"), "heading", unit="deg", none_ok=True)
    if get("switch_at") is not None:
        finite(get("switch_at"), "switch_at", above=0, at_most=duration, unit="s")
    if "min_confidence" in cfg:
        finite(get("min_confidence"), "min_confidence", at_least=0, at_most=1, none_ok=True)


def check_flight_memory(cfg, *, per_robot: int = 0, stored: bool = True) -> None:
    """Refuse a flight recipe's fleets (``n_agents`` x ``fleets`` for ``duration`` s) when
    their estimate exceeds the memory available.

    Args:
        per_robot: what the policy holds per robot, once it is loaded
            (:func:`compass_rl.evaluation.flight.policy_bytes_per_robot`).
        stored: the flight keeps its rollout (``live.py`` keeps one step).
    """
    dt = finite(cfg.env.dt, "env.dt", above=0, unit="s")
    stored = stored and cfg.get("duration") is not None
    steps = round(cfg.duration / dt) if stored else 1
    fleets = cfg.get("fleets", 1)
    check_memory(flight_bytes(cfg.n_agents, fleets, steps, per_robot=per_robot),
                 f"flying {fleets} fleet(s) of {cfg.n_agents} robots"
                 + (f" for {cfg.duration:g} s" if stored else ""),
                 fix="give fewer n_agents, fleets or a shorter duration")


def _gib(n: int) -> str:
    return f"{n / 2 ** 30:.3g} GiB" if n >= 2 ** 27 else f"{n / 2 ** 20:.3g} MiB"


def rounded(value, digits: int = 4):
    """``value`` for a log line: a float to ``digits`` significant digits, anything else
    (None, a count) as it is."""
    if isinstance(value, float) and math.isfinite(value):
        return float(f"{value:.{digits}g}")
    return value

"""Heading conventions and the ground-truth lookup for operator commands.

Frame: x east, y north. Headings follow the aeronautical convention: North 0 deg,
East 90 deg, increasing clockwise, so the velocity for heading ``theta`` at speed
``s`` is ``s * (sin theta, cos theta)``.
"""

from __future__ import annotations

import math
import re

import torch

#: Cruise speed for directional commands (m/s), as in the paper.
CRUISE_SPEED = 5.0

# The 16-point rose, name -> heading in degrees.
_ROSE16 = {
    "north": 0.0, "north-northeast": 22.5, "northeast": 45.0, "east-northeast": 67.5,
    "east": 90.0, "east-southeast": 112.5, "southeast": 135.0, "south-southeast": 157.5,
    "south": 180.0, "south-southwest": 202.5, "southwest": 225.0, "west-southwest": 247.5,
    "west": 270.0, "west-northwest": 292.5, "northwest": 315.0, "north-northwest": 337.5,
}
_ABBREV = {
    "n": "north", "nne": "north-northeast", "ne": "northeast", "ene": "east-northeast",
    "e": "east", "ese": "east-southeast", "se": "southeast", "sse": "south-southeast",
    "s": "south", "ssw": "south-southwest", "sw": "southwest", "wsw": "west-southwest",
    "w": "west", "wnw": "west-northwest", "nw": "northwest", "nnw": "north-northwest",
}
_STOP_WORDS = ("stop", "halt", "hold", "freeze", "stay", "stand still")


def heading_to_velocity(heading_deg: torch.Tensor, speed: torch.Tensor) -> torch.Tensor:
    """Velocity ``speed * (sin theta, cos theta)`` for aeronautical headings.

    Args:
        heading_deg: headings in degrees, any shape ``S``.
        speed: speeds broadcastable to ``S``.

    Returns:
        Tensor of shape ``S + (2,)`` with (east, north) components.
    """
    theta = torch.deg2rad(heading_deg)
    return torch.stack((torch.sin(theta), torch.cos(theta)), dim=-1) * speed.unsqueeze(-1)


def velocity_to_heading(velocity: torch.Tensor) -> torch.Tensor:
    """Aeronautical heading in ``[0, 360)`` degrees of (east, north) vectors ``[..., 2]``."""
    return torch.rad2deg(torch.atan2(velocity[..., 0], velocity[..., 1])) % 360.0


def heading_error(heading_deg, target_deg):
    """Absolute wrapped heading error ``|(h - t + 180) mod 360 - 180|`` in degrees (paper)."""
    return abs((heading_deg - target_deg + 180.0) % 360.0 - 180.0)


def _normalise(text: str) -> str:
    text = text.lower().replace("_", " ")
    text = re.sub(r"\b(north|south)\s*-?\s*(east|west)\b", r"\1\2", text)
    text = re.sub(r"\b(east|west|north|south)\s*-\s*(north|south)(east|west)\b", r"\1-\2\3", text)
    return text


def lookup_command(text: str) -> tuple[float | None, float]:
    """Ground-truth (heading, speed) of a plain operator command.

    Understands stop phrasings, the 16-point rose written out or abbreviated
    ("go east", "head NE", "navigate North-northeast"), its opposites ("the opposite of
    South"), clock positions with twelve at the top ("toward three o'clock") and numeric
    bearings ("travel 135.5"). :meth:`compass_rl.config.Command.from_text` asks the
    command corpus first, so corpus prompts get their human-decoded ground truth.

    Args:
        text: the operator's command.

    Returns:
        ``(heading_deg, speed)``; heading is ``None`` for stop commands (speed 0).

    Raises:
        ValueError: if no heading can be read from ``text``.
    """
    norm = _normalise(text)
    words = re.findall(r"[a-z]+(?:-[a-z]+)*", norm)
    if any(w in norm for w in _STOP_WORDS if " " in w) or any(w in _STOP_WORDS for w in words):
        return None, 0.0
    flip = 180.0 if re.search(r"\b(opposite|reverse of|away from)\b", norm) else 0.0
    for word in words:
        if word in _ROSE16:
            return (_ROSE16[word] + flip) % 360.0, CRUISE_SPEED
    for word in re.findall(r"\b[a-zA-Z]{1,3}\b", text):
        if word.isupper() and word.lower() in _ABBREV:
            return _ROSE16[_ABBREV[word.lower()]], CRUISE_SPEED
    clock = re.search(r"\b(\w+)\s+o'?\s?clock", norm)
    if clock:
        hours = ["twelve", "one", "two", "three", "four", "five", "six", "seven", "eight",
                 "nine", "ten", "eleven"]
        token = clock.group(1)
        hour = int(token) % 12 if token.isdigit() else (hours.index(token) if token in hours else None)
        if hour is not None:
            return hour * 30.0, CRUISE_SPEED
    number = re.search(r"(-?\d+(?:\.\d+)?)", norm)
    if number:
        value = float(number.group(1))
        if math.isfinite(value):
            return value % 360.0, CRUISE_SPEED
    raise ValueError(
        f"unknown command {text!r}: no heading could be read from it; pass heading=<degrees> "
        "(North 0, East 90, clockwise) or use a compass direction, a clock position or 'stop'"
    )

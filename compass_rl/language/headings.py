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
#: Longest operator command accepted, in characters (the longest corpus prompt has 67).
MAX_COMMAND_CHARS = 200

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
# Verbs that ask for motion without naming a direction ("stop, then go").
_MOVE_WORDS = ("go", "going", "keep", "continue", "resume", "proceed", "advance", "start")
# Words that turn a command around ("do not go north"); the corpus's own prompts that hold
# one ("do not move") are read from the corpus, not from their words.
_NEGATION = re.compile(r"\b(not|no|never|don'?t|doesn'?t|won'?t|can'?t|cannot|nor|neither|"
                       r"avoid|except|instead of|rather than)\b")
# A number read as a bearing: not a clock position, not a speed, a length, a time or a count.
_BEARING = re.compile(r"(?<![\w.])(-?\d+(?:\.\d+)?)(?![\w.]|\s*(?:o'?\s?clock|m/s|km/h|mph|"
                      r"m\b|meters?\b|metres?\b|s\b|sec|seconds?\b|minutes?\b|robots?\b|%))")
_CLOCK_HOURS = ("twelve", "one", "two", "three", "four", "five", "six", "seven", "eight", "nine",
                "ten", "eleven")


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


def wrap_heading(heading_deg: float) -> float:
    """``heading_deg`` wrapped into ``[0, 360)`` degrees (``400 -> 40``, ``-90 -> 270``)."""
    wrapped = float(heading_deg) % 360.0
    return 0.0 if wrapped >= 360.0 else wrapped  # -1e-20 % 360 rounds to 360


def _quote(text: str) -> str:
    """``text`` for a one-line message: repr, cut to its first 60 characters."""
    return repr(text if len(text) <= 60 else text[:60] + "...")


def check_command_text(text: str) -> None:
    """Refuse a command longer than :data:`MAX_COMMAND_CHARS` (without echoing all of it).

    Raises:
        ValueError: the text is too long.
    """
    if len(text) > MAX_COMMAND_CHARS:
        raise ValueError(f"command {_quote(text)} has {len(text)} characters: commands are "
                         f"capped at {MAX_COMMAND_CHARS}; shorten it (for a long description "
                         "give a short command and heading=<degrees>)")


def _normalise(text: str) -> str:
    text = text.lower().replace("_", " ").replace("\u2019", "'")
    text = re.sub(r"\b(north|south)\s*-?\s*(east|west)\b", r"\1\2", text)
    text = re.sub(r"\b(east|west|north|south)\s*-\s*(north|south)(east|west)\b", r"\1-\2\3", text)
    return text


def _directions(text: str, norm: str) -> dict[str, float]:
    """Every direction named in the command, ``{as written: heading}``: rose words,
    upper-case abbreviations, clock positions and numeric bearings."""
    found = {}
    flip = 180.0 if re.search(r"\b(opposite|reverse of|away from)\b", norm) else 0.0
    for word in re.findall(r"[a-z]+(?:-[a-z]+)*", norm):
        if word in _ROSE16:
            found[word] = (_ROSE16[word] + flip) % 360.0
    for word in re.findall(r"\b[a-zA-Z]{1,3}\b", text):
        if word.isupper() and word.lower() in _ABBREV:
            found[word] = (_ROSE16[_ABBREV[word.lower()]] + flip) % 360.0
    for token in re.findall(r"\b(\w+)\s+o'?\s?clock", norm):
        hour = int(token) % 12 if token.isdigit() else (
            _CLOCK_HOURS.index(token) if token in _CLOCK_HOURS else None)
        if hour is not None:
            found[f"{token} o'clock"] = (hour * 30.0 + flip) % 360.0
    for number in _BEARING.findall(norm):
        if math.isfinite(float(number)):
            found.setdefault(number, wrap_heading(float(number)))
    return found


def _ambiguous(text: str, why: str) -> ValueError:
    return ValueError(f"command {_quote(text)} is ambiguous ({why}): give heading=<degrees> "
                      "(North 0, East 90, clockwise) or rephrase it as one direction or 'stop'")


def lookup_command(text: str) -> tuple[float | None, float]:
    """Ground-truth (heading, speed) of a plain operator command.

    Understands stop phrasings, the 16-point rose written out or abbreviated
    ("go east", "head NE", "navigate North-northeast"), its opposites ("the opposite of
    South"), clock positions with twelve at the top ("toward three o'clock") and numeric
    bearings ("travel 135.5"). A command it cannot read as exactly one of these is
    refused rather than guessed: two different directions ("north, then south"), a
    negation ("do not go north") or a move together with a stop ("stop, then go east").
    :meth:`compass_rl.config.Command.from_text` asks the command corpus first, so corpus
    prompts get their human-decoded ground truth and are never refused.

    Args:
        text: the operator's command, at most :data:`MAX_COMMAND_CHARS` characters.

    Returns:
        ``(heading_deg, speed)`` with the heading in ``[0, 360)``; heading is ``None`` for
        stop commands (speed 0).

    Raises:
        ValueError: the command is too long, ambiguous, or no heading can be read from it.
    """
    check_command_text(text)
    norm = _normalise(text)
    words = re.findall(r"[a-z]+(?:-[a-z]+)*", norm)
    negation = _NEGATION.search(norm)
    if negation:
        raise _ambiguous(text, f"a negation: {negation.group(0)}")
    stops = [w for w in _STOP_WORDS if (w in norm if " " in w else w in words)]
    directions = _directions(text, norm)
    moves = [w for w in words if w in _MOVE_WORDS]
    if stops and (directions or moves):
        raise _ambiguous(text, f"a move and a stop: {', '.join([*directions, *moves][:3])} and "
                               f"{stops[0]}")
    if stops:
        return None, 0.0
    headings = sorted(set(directions.values()))
    if len(headings) > 1:
        raise _ambiguous(text, f"different directions: {', '.join(directions)}")
    if headings:
        return headings[0], CRUISE_SPEED
    raise ValueError(
        f"unknown command {_quote(text)}: no heading could be read from it; pass "
        "heading=<degrees> (North 0, East 90, clockwise) or use a compass direction, a clock "
        "position or 'stop'"
    )

"""The page's messages: read from the websocket's text and checked against their schema.

:func:`parse` turns one websocket text into a JSON object, refusing text over
:data:`MAX_BYTES` and nesting deeper than :data:`MAX_DEPTH` (counted before ``json.loads``
runs, without recursion); :func:`validate` checks one message's keys, types and ranges
before :meth:`~compass_rl.live.session.LiveSession.handle` acts on it. A refusal is a
:class:`MessageError` whose text names the key, what was given and what to give.

The messages (keys other than those listed are refused):

==========  =====================================================================
``type``    the other keys
==========  =====================================================================
command     ``text`` (a string), ``heading`` (degrees, a finite number, or null),
            ``robots`` (robot indices, whole numbers in [0, n), or null: the fleet)
pause       ``paused`` (true or false; absent: toggle)
reset       none
rate        ``value`` (the rate multiplier, a finite number > 0)
faults      ``loss`` (a probability in [0, 1]), ``delay`` (whole control steps in
            [0, :data:`MAX_DELAY`]); absent: 0
==========  =====================================================================
"""

from __future__ import annotations

import json
import math
import re

#: The longest message the page may send [bytes of UTF-8].
MAX_BYTES = 64 * 1024
#: The deepest nesting of JSON arrays and objects a message may hold.
MAX_DEPTH = 16
#: The longest message delay the faults take [control steps].
MAX_DELAY = 100
#: The keys each message type may carry, beside ``type``.
KEYS = {"command": ("text", "heading", "robots"), "pause": ("paused",), "reset": (),
        "rate": ("value",), "faults": ("loss", "delay")}

# a JSON string (skipped whole; an unterminated one runs to the end) or one bracket: one
# pass over the text, never back
_TOKENS = re.compile(r'"(?:[^"\\]|\\.)*"?|[\[\]{}]', re.DOTALL)


class MessageError(ValueError):
    """A message from the page that cannot be acted on."""


def parse(text: str) -> dict:
    """The JSON object in one websocket text.

    Raises:
        MessageError: text over :data:`MAX_BYTES`, nested deeper than :data:`MAX_DEPTH`,
            not JSON, or JSON that is not an object.
    """
    size = len(text.encode("utf-8", "surrogatepass"))
    if size > MAX_BYTES:
        raise MessageError(f"the message is {size} bytes long: send at most {MAX_BYTES} "
                           "bytes (one JSON object)")
    if _too_deep(text):
        raise MessageError(f"the message nests arrays and objects more than {MAX_DEPTH} "
                           f"deep: send a JSON object nested at most {MAX_DEPTH} deep")
    try:
        message = json.loads(text)
    except (ValueError, RecursionError) as err:  # JSONDecodeError, an over-long integer
        raise MessageError(f"the message is not JSON ({_clip(str(err), 120)}): send one "
                           "JSON object such as {\"type\": \"reset\"}") from None
    if not isinstance(message, dict):
        raise MessageError(f"the message is a JSON {type(message).__name__}: send one JSON "
                           "object with a type, such as {\"type\": \"reset\"}")
    return message


def _too_deep(text: str) -> bool:
    """Whether the arrays and objects of ``text`` nest deeper than :data:`MAX_DEPTH`
    (brackets inside strings skipped), counted in a loop."""
    depth = 0
    for token in _TOKENS.finditer(text):
        bracket = token.group()
        if bracket in ("[", "{"):
            depth += 1
            if depth > MAX_DEPTH:
                return True
        elif bracket in ("]", "}"):
            depth = max(depth - 1, 0)
    return False


def validate(message, n: int) -> dict:
    """``message`` checked against its type's schema, for a fleet of ``n`` robots.

    Returns:
        ``message`` itself.

    Raises:
        MessageError: not an object, an unknown type or key, or a value of the wrong type
            or out of its range.
    """
    if not isinstance(message, dict):
        raise MessageError(f"the message is {_given(message)}: send a JSON object with a "
                           f"type, one of {sorted(KEYS)}")
    kind = message.get("type")
    if not isinstance(kind, str) or kind not in KEYS:
        raise MessageError(f"unknown message type {_given(kind)}: send one of {sorted(KEYS)}")
    extra = sorted(str(key) for key in message if key != "type" and key not in KEYS[kind])
    if extra:
        allowed = ", ".join(KEYS[kind]) or "no other key"
        raise MessageError(f"unknown key {_given(extra[0])} in a {kind} message: "
                           f"give {allowed}")
    if kind == "command":
        _command(message, n)
    elif kind == "pause":
        if "paused" in message and not isinstance(message["paused"], bool):
            raise MessageError(f"paused={_given(message['paused'])} is invalid: give true or "
                               "false, or leave it out to toggle")
    elif kind == "rate":
        value = message.get("value")
        if not _finite(value) or value <= 0:
            raise MessageError(f"value={_given(value)} is invalid: give the rate multiplier, "
                               "a number > 0")
    elif kind == "faults":
        _faults(message)
    return message


def _command(message: dict, n: int) -> None:
    text = message.get("text", "")
    if not isinstance(text, str):
        raise MessageError(f"text={_given(text)} is invalid: give the command as a string")
    heading = message.get("heading")
    if heading is not None and not _finite(heading):
        raise MessageError(f"heading={_given(heading)} is invalid: give a number of degrees "
                           "(North 0, East 90, clockwise) or leave it empty")
    robots = message.get("robots")
    if robots is None:
        return
    if not isinstance(robots, list):
        raise MessageError(f"robots={_given(robots)} is invalid: give a list of robot "
                           f"indices, whole numbers in [0, {n}), or null for the fleet")
    for i, robot in enumerate(robots):
        if not (isinstance(robot, int) and not isinstance(robot, bool) and 0 <= robot < n):
            raise MessageError(f"robots[{i}]={_given(robot)} is invalid: give robot indices, "
                               f"whole numbers in [0, {n})")


def _faults(message: dict) -> None:
    loss, delay = message.get("loss", 0.0), message.get("delay", 0)
    if not _finite(loss) or not 0 <= loss <= 1:
        raise MessageError(f"loss={_given(loss)} is invalid: give a probability in [0, 1]")
    if not (isinstance(delay, int) and not isinstance(delay, bool) and 0 <= delay <= MAX_DELAY):
        raise MessageError(f"delay={_given(delay)} is invalid: give a whole number of control "
                           f"steps in [0, {MAX_DELAY}]")


def _finite(value) -> bool:
    """A finite int or float, not a bool (ints beyond a float's range are not finite)."""
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        return False
    try:
        return math.isfinite(value)
    except OverflowError:
        return False


def _given(value) -> str:
    """``value`` as the refusal shows it: as JSON writes it (the page's language; else its
    repr), clipped to 40 characters."""
    try:
        return _clip(json.dumps(value, ensure_ascii=False), 40)
    except (TypeError, ValueError):  # not JSON (a Python caller's value), or too long an int
        try:
            return _clip(repr(value), 40)
        except ValueError:
            return f"a {value.bit_length()}-bit integer"


def _clip(text: str, limit: int) -> str:
    return text if len(text) <= limit else text[:limit - 1] + "…"

"""Live flight: steer a fleet from a browser, in real time (``recipes/live.py``).

:class:`LiveSession` flies the fleet in its own thread and handles the page's messages;
:mod:`compass_rl.live.server` serves the page (``static/``) and its websocket to the page
alone (its Host, Origin and per-run token checked); :mod:`compass_rl.live.messages` checks
each message against its schema before the session acts on it;
:class:`ProgramBank` adds the programs of new commands to a trained policy in flight.
"""

from compass_rl.live.programs import ProgramBank, TraceSettings
from compass_rl.live.session import LiveSession, build_frame, fault_support

__all__ = ["LiveSession", "ProgramBank", "TraceSettings", "build_frame", "fault_support"]

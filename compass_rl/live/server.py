"""The page and its websocket: starlette for the routes, uvicorn to serve them.

``GET /`` is the page (``static/index.html``, plain HTML and JavaScript), ``/static/`` its
files, and ``/ws`` one websocket per page: the server sends every new frame of the
:class:`~compass_rl.live.session.LiveSession` (JSON, at most :data:`MAX_FRAME_HZ` per
second) and the replies to the page's messages; the page sends commands and controls as
JSON objects (:mod:`compass_rl.live.messages` reads and checks them, then
:meth:`LiveSession.handle` acts).

Every request passes a :class:`Guard` first: its ``Host`` must be the page's own address
(DNS rebinding is refused), its ``Origin``, if it has one, an allowed origin, and the
websocket needs an allowed ``Origin`` and the run's token (``/ws?token=...``). A refused
request is one line on stderr and an HTTP 403 (a websocket: close code 1008).
"""

from __future__ import annotations

import asyncio
import ipaddress
import json
import re
import secrets
import socket
import sys
from dataclasses import dataclass
from importlib.resources import files
from urllib.parse import parse_qs, urlsplit

from starlette.applications import Starlette
from starlette.datastructures import Headers
from starlette.middleware import Middleware
from starlette.responses import FileResponse, PlainTextResponse
from starlette.routing import Mount, Route, WebSocketRoute
from starlette.staticfiles import StaticFiles
from starlette.websockets import WebSocket, WebSocketClose, WebSocketDisconnect

from compass_rl.errors import one_line
from compass_rl.live.messages import MessageError, parse

#: The most frames a page is sent per second (a faster flight skips frames, not steps).
MAX_FRAME_HZ = 30.0
#: The folder of the page's files inside the package.
STATIC = files("compass_rl.live") / "static"
#: The websocket close code of a refused connection (policy violation).
POLICY_VIOLATION = 1008
#: The names a loopback-bound page also answers to.
LOOPBACK_NAMES = ("localhost", "127.0.0.1", "::1")
# a token as it may stand in a URL unescaped
_TOKEN = re.compile(r"[A-Za-z0-9_-]+")


def check_host(host: str, allow_remote: bool) -> str | None:
    """Refuse a host the page would be reachable on from other machines, unless allowed.

    Returns:
        A one-line warning for an allowed non-loopback host, else None.

    Raises:
        ValueError: a non-loopback host without ``allow_remote``.
    """
    if host == "localhost" or _is_loopback(host):
        return None
    if not allow_remote:
        raise ValueError(f"host={host!r} is not a loopback address: anyone who can reach it "
                         "could steer the fleet (the page has no login); serve on "
                         "host=127.0.0.1, or pass allow_remote=true to serve on the network")
    return (f"warning: serving on {host}, not loopback: anyone who can reach this machine can "
            "steer the fleet")


def _is_loopback(host: str) -> bool:
    address = _address(host)
    return address is not None and address.is_loopback


def _address(host: str):
    """``host`` as an IP address, None for a name."""
    try:
        return ipaddress.ip_address(host)
    except ValueError:
        return None


def check_port(port) -> int:
    """``port``, a whole number in 0..65535 (0: a free one).

    Raises:
        ValueError: anything else (a bool, a float, a string, out of range).
    """
    if isinstance(port, bool) or not isinstance(port, int) or not 0 <= port <= 65535:
        raise ValueError(f"port={_shown(repr(port))} is invalid: give a port in 0..65535 "
                         "(0 picks a free one)")
    return port


def check_token(token) -> str:
    """The run's token: ``token`` as given, or a random one (``secrets.token_urlsafe``) for
    None.

    Raises:
        ValueError: not a string of letters, digits, ``-`` and ``_``.
    """
    if token is None:
        return secrets.token_urlsafe(32)
    if not isinstance(token, str) or not _TOKEN.fullmatch(token):
        raise ValueError(f"token={_shown(repr(token))} is invalid: give letters, digits, '-' "
                         "and '_' (quote an all-digit one: token=\"'0123'\"), or null for a "
                         "random one")
    return token


def check_origins(origins) -> list[str]:
    """``origins`` (``scheme://host[:port]`` each) as ``scheme://host:port``.

    Raises:
        ValueError: not a list of such strings.
    """
    if isinstance(origins, (str, bytes)) or not isinstance(origins, (list, tuple)):
        raise ValueError(f"allowed_origins={_shown(repr(origins))} is invalid: give a list of "
                         "origins such as [http://myhost.lan:8765], or []")
    read = []
    for i, origin in enumerate(origins):
        normal = _read_origin(origin) if isinstance(origin, str) else None
        if normal is None:
            raise ValueError(f"allowed_origins[{i}]={_shown(repr(origin))} is invalid: give an "
                             "origin as http://host:port (no path)")
        read.append(normal)
    return read


@dataclass(frozen=True)
class Guard:
    """Who may use the page.

    Attributes:
        address: the page's own ``host:port`` (as a script's ``Origin`` names it).
        hosts: the ``Host`` values it answers to (``host:port``, lower case).
        origins: the ``Origin`` values it takes (``scheme://host:port``).
        token: the run's token, asked of every websocket (``/ws?token=...``).
    """

    address: str
    hosts: frozenset
    origins: frozenset
    token: str

    def refusal(self, scope) -> str | None:
        """Why the request of ``scope`` is refused (one line), or None to let it through."""
        headers = Headers(scope=scope)
        websocket = scope["type"] == "websocket"
        what = ("a websocket" if websocket
                else f"{_shown(scope.get('method', 'GET'))} {_shown(scope['path'])}")
        host = headers.get("host")
        if host is None:
            return f"{what} without a Host header"
        if _read_netloc(host) not in self.hosts:
            return (f"{what} for Host {_shown(host)} (not this page's address; if that name is "
                    f"yours, allow it with allowed_origins=[http://{_shown(host)}])")
        origin = headers.get("origin")
        if origin is None and websocket:
            return (f"{what} without an Origin (a browser sends one; a script sends Origin: "
                    f"http://{self.address})")
        if origin is not None and _read_origin(origin) not in self.origins:
            return (f"{what} from Origin {_shown(origin)} (not this page; if it is yours, "
                    f"allow it with allowed_origins=[{_shown(origin)}])")
        if websocket:
            query = parse_qs(scope.get("query_string", b"").decode("latin-1"))
            given = query.get("token", [""])[-1]
            if not given:
                return (f"{what} without the page's token (open the address live.py printed: "
                        "it carries ?token=...)")
            if not secrets.compare_digest(given.encode(), self.token.encode()):
                return (f"{what} with a wrong token (open the address live.py printed: it "
                        "carries ?token=...)")
        return None


def guard_for(names, port: int, *, allowed_origins=(), token=None) -> Guard:
    """The guard of a page served on port ``port`` of the host ``names`` (the host asked
    for, the address bound); a loopback or all-interfaces bind also answers to
    ``localhost``, ``127.0.0.1`` and ``[::1]``. ``allowed_origins`` adds origins (and their
    ``host:port`` as Host names); ``token`` None draws a random one.

    Raises:
        ValueError: an allowed origin or the token cannot be used (:func:`check_origins`,
            :func:`check_token`).
    """
    extra = check_origins(list(allowed_origins))
    hosts = []
    for name in names:
        name = name.strip("[]")
        hosts.append(_netloc(name, port))
        address = _address(name)
        if name == "localhost" or (address is not None and (address.is_loopback
                                                             or address.is_unspecified)):
            hosts += [_netloc(other, port) for other in LOOPBACK_NAMES]
    own = {f"http://{host}" for host in hosts}
    hosts += [origin.split("://", 1)[1] for origin in extra]
    return Guard(address=hosts[0], hosts=frozenset(hosts), origins=frozenset(own | set(extra)),
                 token=check_token(token))


class Guarded:
    """Pure-ASGI middleware: a request its ``guard`` refuses is logged in one line on stderr
    and answered with an HTTP 403 (a websocket: closed with :data:`POLICY_VIOLATION`)."""

    def __init__(self, app, guard: Guard):
        self.app, self.guard = app, guard

    async def __call__(self, scope, receive, send):
        why = self.guard.refusal(scope) if scope["type"] in ("http", "websocket") else None
        if why is None:
            await self.app(scope, receive, send)
            return
        print(f"live: refused {why}", file=sys.stderr, flush=True)
        if scope["type"] == "websocket":
            await WebSocketClose(code=POLICY_VIOLATION)(scope, receive, send)
        else:
            await PlainTextResponse("forbidden: this page answers its own address only\n",
                                    status_code=403)(scope, receive, send)


def _netloc(host: str, port: int) -> str:
    host = host.lower()
    return f"[{host}]:{port}" if ":" in host else f"{host}:{port}"


def _read_netloc(value: str, default_port: int = 80) -> str | None:
    """``host[:port]`` (a Host header) as ``host:port``, lower case; None if it is not one."""
    if not value or any(c in value for c in "/?#@\\") or not value.isprintable():
        return None
    try:
        split = urlsplit(f"//{value}")
        port = split.port
    except ValueError:  # a port out of range or not a number
        return None
    if not split.hostname:
        return None
    return _netloc(split.hostname, default_port if port is None else port)


def _read_origin(value: str) -> str | None:
    """An origin (``http(s)://host[:port]``) as ``scheme://host:port``; None if it is not
    one."""
    scheme, sep, netloc = value.partition("://")
    if not sep or scheme.lower() not in ("http", "https"):
        return None
    netloc = _read_netloc(netloc.removesuffix("/"), 443 if scheme.lower() == "https" else 80)
    return None if netloc is None else f"{scheme.lower()}://{netloc}"


def _shown(value) -> str:
    """``value`` as a log line or a refusal shows it: a short printable string as it is,
    anything else as its repr, clipped to 80 characters."""
    text = value if isinstance(value, str) and value.isprintable() else repr(value)
    return text if len(text) <= 80 else text[:79] + "…"


def make_app(session, guard: Guard) -> Starlette:
    """The page's routes over ``session``, behind ``guard``."""

    async def page(request):
        return FileResponse(str(STATIC / "index.html"), media_type="text/html")

    async def stream(ws: WebSocket):
        await ws.accept()
        sender = asyncio.create_task(_send_frames(ws, session))
        try:
            while (text := await _receive(ws)) is not None:
                try:
                    message = parse(text)
                except MessageError as err:
                    reply = session.set_status("error", one_line(err))
                else:
                    reply = await asyncio.to_thread(session.handle, message)
                await ws.send_text(json.dumps({**reply, "reply": True}))
        except WebSocketDisconnect:
            pass
        finally:
            sender.cancel()

    return Starlette(routes=[Route("/", page),
                             Mount("/static", app=StaticFiles(directory=str(STATIC))),
                             WebSocketRoute("/ws", stream)],
                     middleware=[Middleware(Guarded, guard=guard)])


async def _receive(ws: WebSocket) -> str | None:
    """The next message's text (a binary one read as UTF-8); None once the page is gone."""
    message = await ws.receive()
    if message["type"] == "websocket.disconnect":
        return None
    if message.get("text") is not None:
        return message["text"]
    return (message.get("bytes") or b"").decode("utf-8", "replace")


async def _send_frames(ws: WebSocket, session) -> None:
    seen = -1
    try:
        while True:
            if session.frame_seq != seen:
                seen = session.frame_seq
                await ws.send_text(session.frame)
            await asyncio.sleep(1.0 / MAX_FRAME_HZ)
    except (WebSocketDisconnect, RuntimeError):  # the page went away
        return


def bind(host: str, port: int) -> socket.socket:
    """A listening socket on ``host:port`` (port 0: a free one).

    Raises:
        ValueError: the address cannot be bound (in use, or not this machine's).
    """
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    sock = socket.socket(family, socket.SOCK_STREAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    try:
        sock.bind((host, port))
    except OSError as err:
        sock.close()
        raise ValueError(f"cannot serve on {host}:{port} ({err.strerror}): give another port "
                         "(port=0 picks a free one) or host") from None
    sock.listen(64)
    return sock


def url_of(sock: socket.socket, token: str | None = None) -> str:
    """The page's address on ``sock`` (with ``?token=`` when ``token`` is given)."""
    host, port = sock.getsockname()[:2]
    url = f"http://[{host}]:{port}/" if ":" in host else f"http://{host}:{port}/"
    return url if token is None else f"{url}?token={token}"


def serve(session, sock: socket.socket, guard: Guard, *, duration: float | None = None) -> None:
    """Serve the page on ``sock`` behind ``guard`` until interrupted (Ctrl-C, SIGTERM) or
    for ``duration`` wall seconds; prints the page's address, with its token, to stderr
    first."""
    import threading

    import uvicorn

    server = uvicorn.Server(uvicorn.Config(make_app(session, guard), log_level="warning",
                                           lifespan="off", ws_max_size=1 << 20))
    timer = None
    if duration is not None:
        timer = threading.Timer(duration, lambda: setattr(server, "should_exit", True))
        timer.daemon = True
        timer.start()
    print(f"live: {url_of(sock, guard.token)}", file=sys.stderr, flush=True)
    try:
        server.run(sockets=[sock])
    finally:
        if timer is not None:
            timer.cancel()

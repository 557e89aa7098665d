"""The page and its websocket: starlette for the routes, uvicorn to serve them.

``GET /`` is the page (``static/index.html``, plain HTML and JavaScript), ``/static/`` its
files, and ``/ws`` one websocket per page: the server sends every new frame of the
:class:`~compass_rl.live.session.LiveSession` (JSON, at most :data:`MAX_FRAME_HZ` per
second) and the replies to the page's messages; the page sends commands and controls as
JSON objects (see :meth:`LiveSession.handle`).
"""

from __future__ import annotations

import asyncio
import ipaddress
import json
import socket
import sys
from importlib.resources import files

from starlette.applications import Starlette
from starlette.responses import FileResponse
from starlette.routing import Mount, Route, WebSocketRoute
from starlette.staticfiles import StaticFiles
from starlette.websockets import WebSocket, WebSocketDisconnect

#: The most frames a page is sent per second (a faster flight skips frames, not steps).
MAX_FRAME_HZ = 30.0
#: The folder of the page's files inside the package.
STATIC = files("compass_rl.live") / "static"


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
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def make_app(session) -> Starlette:
    """The page's routes over ``session``."""

    async def page(request):
        return FileResponse(str(STATIC / "index.html"), media_type="text/html")

    async def stream(ws: WebSocket):
        await ws.accept()
        sender = asyncio.create_task(_send_frames(ws, session))
        try:
            while True:
                text = await ws.receive_text()
                try:
                    message = json.loads(text)
                except json.JSONDecodeError:
                    message = None
                reply = await asyncio.to_thread(session.handle, message)
                await ws.send_text(json.dumps({**reply, "reply": True}))
        except WebSocketDisconnect:
            pass
        finally:
            sender.cancel()

    return Starlette(routes=[Route("/", page),
                             Mount("/static", app=StaticFiles(directory=str(STATIC))),
                             WebSocketRoute("/ws", stream)])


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


def url_of(sock: socket.socket) -> str:
    host, port = sock.getsockname()[:2]
    return f"http://[{host}]:{port}/" if ":" in host else f"http://{host}:{port}/"


def serve(session, sock: socket.socket, *, duration: float | None = None) -> None:
    """Serve the page on ``sock`` until interrupted (Ctrl-C, SIGTERM) or for ``duration``
    wall seconds; prints the page's address to stderr first."""
    import threading

    import uvicorn

    server = uvicorn.Server(uvicorn.Config(make_app(session), log_level="warning",
                                           lifespan="off", ws_max_size=1 << 20))
    timer = None
    if duration is not None:
        timer = threading.Timer(duration, lambda: setattr(server, "should_exit", True))
        timer.daemon = True
        timer.start()
    print(f"live: {url_of(sock)}", file=sys.stderr, flush=True)
    try:
        server.run(sockets=[sock])
    finally:
        if timer is not None:
            timer.cancel()

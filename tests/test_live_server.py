"""Live flight's server: the page's routes, its guard (Host, Origin, the run's token), the
schema of the page's messages, the host and port checks and the recipe's config."""

import json
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
from hydra import compose, initialize_config_dir
from starlette.testclient import TestClient
from starlette.websockets import WebSocketDisconnect
from test_live import expert_session

from compass_rl.live.messages import MAX_BYTES, MAX_DEPTH
from compass_rl.live.server import (POLICY_VIOLATION, bind, check_host, check_origins,
                                    check_port, check_token, guard_for, make_app, serve)

ROOT = Path(__file__).resolve().parents[1]


# ---------------------------------------------------------------- the server
PAGE = "127.0.0.1:8765"
TOKEN = "test-token"


def page_client(session, allowed_origins=()):
    """The app of ``session`` served on 127.0.0.1:8765 with the token TOKEN."""
    guard = guard_for(["127.0.0.1"], 8765, allowed_origins=allowed_origins, token=TOKEN)
    return TestClient(make_app(session, guard), base_url=f"http://{PAGE}")


def socket_of(client, token=TOKEN, origin=f"http://{PAGE}", host=PAGE):
    """The page's websocket as a browser on ``origin`` opens it (None: no Origin sent)."""
    headers = {} if origin is None else {"origin": origin}
    query = "" if token is None else f"?token={token}"
    return client.websocket_connect(f"ws://{host}/ws{query}", headers=headers)


def reply_to(ws, text: str) -> dict:
    """The reply to ``text`` (the frames before it skipped)."""
    ws.send_text(text)
    while (reply := ws.receive_json()).get("type") == "frame":
        pass
    return reply


def refused(client, capsys, **kwargs) -> str:
    """The one line logged for a websocket the guard closes with 1008."""
    capsys.readouterr()
    with pytest.raises(WebSocketDisconnect) as closed:
        with socket_of(client, **kwargs) as ws:
            ws.receive_json()
    assert closed.value.code == POLICY_VIOLATION
    lines = capsys.readouterr().err.splitlines()
    assert len(lines) == 1 and lines[0].startswith("live: refused a websocket ")
    return lines[0]


def test_page_and_websocket():
    session = expert_session()
    client = page_client(session)
    page = client.get("/")
    assert page.status_code == 200 and 'id="command"' in page.text and "<canvas" in page.text
    assert client.get("/static/live.js").status_code == 200
    with socket_of(client) as ws:
        frame = ws.receive_json()
        assert frame["type"] == "frame" and frame["n"] == 16 and len(frame["pos"]) == 16
        assert frame["policy"] == "expert" and frame["r_c"] == 4.0
        reply = reply_to(ws, '{"type": "command", "text": "do a barrel roll"}')
        assert reply["type"] == "error" and reply["reply"]
        assert reply["message"].startswith("unknown command 'do a barrel roll'")
        assert reply_to(ws, "not json")["message"].startswith("the message is not JSON")


def test_a_foreign_origin_is_refused_and_the_fleet_flies_on(capsys):
    session = expert_session()
    client = page_client(session)
    line = refused(client, capsys, origin="http://evil.example")
    assert line == ("live: refused a websocket from Origin http://evil.example (not this page; "
                    "if it is yours, allow it with allowed_origins=[http://evil.example])")
    assert [c.text for c in session.commands] == ["go east"]
    assert "without an Origin" in refused(client, capsys, origin=None)
    response = client.get("/", headers={"origin": "http://evil.example"})
    assert response.status_code == 403  # any request with a foreign Origin
    for origin in ("http://localhost:8765", "http://[::1]:8765", f"http://{PAGE}"):
        with socket_of(client, origin=origin) as ws:
            assert reply_to(ws, '{"type": "reset"}')["type"] == "info"


def test_a_foreign_host_is_refused_on_every_route(capsys):
    client = page_client(expert_session())
    for path in ("/", "/static/live.js"):
        capsys.readouterr()
        response = client.get(path, headers={"host": "evil.example:8765"})
        assert response.status_code == 403
        assert capsys.readouterr().err.splitlines() == [
            f"live: refused GET {path} for Host evil.example:8765 (not this page's address; "
            "if that name is yours, allow it with allowed_origins=[http://evil.example:8765])"]
    assert client.get("/", headers={"host": "127.0.0.1:9999"}).status_code == 403
    capsys.readouterr()  # a forged line break stays inside its one line
    assert client.get("/%0Alive: forged", headers={"host": "evil\x01:8765"}).status_code == 403
    assert len(capsys.readouterr().err.splitlines()) == 1
    for host in ("localhost:8765", "[::1]:8765", "LOCALHOST:8765"):  # a loopback bind's names
        assert client.get("/", headers={"host": host}).status_code == 200
    # DNS rebinding: the attacker's name resolves to 127.0.0.1, the browser sends its Host
    line = refused(client, capsys, host="evil.example:8765", origin="http://evil.example:8765")
    assert "for Host evil.example:8765" in line


def test_allowed_origins_add_a_name_for_the_page():
    with pytest.raises(ValueError, match=r"allowed_origins\[0\]='myhost' is invalid"):
        guard_for(["127.0.0.1"], 8765, allowed_origins=["myhost"])
    with pytest.raises(ValueError, match="allowed_origins='http://a:1' is invalid: give a list"):
        check_origins("http://a:1")
    assert check_origins(["HTTP://MyHost.lan:8765/", "https://x.y"]) == [
        "http://myhost.lan:8765", "https://x.y:443"]
    client = page_client(expert_session(), allowed_origins=["http://myhost.lan:8765"])
    assert client.get("/", headers={"host": "myhost.lan:8765"}).status_code == 200
    with socket_of(client, origin="http://myhost.lan:8765", host="myhost.lan:8765") as ws:
        assert reply_to(ws, '{"type": "reset"}')["type"] == "info"
    # an all-interfaces bind answers to its loopback names (other names: allowed_origins)
    wildcard = guard_for(["0.0.0.0"], 8765, token=TOKEN)
    assert {"0.0.0.0:8765", "localhost:8765", "127.0.0.1:8765"} <= wildcard.hosts


def test_the_socket_asks_for_the_token(capsys):
    session = expert_session()
    client = page_client(session)
    assert "without the page's token" in refused(client, capsys, token=None)
    assert "without the page's token" in refused(client, capsys, token="")
    line = refused(client, capsys, token="test-tokeN")
    assert "with a wrong token" in line and TOKEN not in line
    assert "wrong token" in refused(client, capsys, token="%C3%A9")  # not ASCII
    assert [c.text for c in session.commands] == ["go east"]
    assert len(check_token(None)) >= 40 and check_token(None) != check_token(None)
    assert check_token("a-Fixed_token") == "a-Fixed_token"
    for token in ("", "has space", 12345, "a&b"):
        with pytest.raises(ValueError, match="token=.* is invalid"):
            check_token(token)


OVERSIZE = '{"type":"command","text":"' + "x" * MAX_BYTES + '"}'
BAD_MESSAGES = [
    ('{"type":"command","text":"go north","robots":[1e30]}',
     "robots[0]=1e+30 is invalid: give robot indices, whole numbers in [0, 16)"),
    ('{"type":"command","text":"go north","robots":[1000000000000000000000000000000]}',
     "robots[0]=1000000000000000000000000000000 is invalid: give robot indices, whole numbers "
     "in [0, 16)"),
    ('{"type":"command","text":"go north","robots":[1.7]}',
     "robots[0]=1.7 is invalid: give robot indices, whole numbers in [0, 16)"),
    ('{"type":"command","text":"go north","robots":[0,true]}',
     "robots[1]=true is invalid: give robot indices, whole numbers in [0, 16)"),
    ('{"type":"command","text":"go north","robots":[-1]}', "robots[0]=-1 is invalid"),
    ('{"type":"command","text":"go north","robots":3}', "robots=3 is invalid: give a list"),
    ('{"type":"command","text":"go north","heading":true}',
     "heading=true is invalid: give a number of degrees"),
    ('{"type":"command","text":"go north","heading":1e400}', "heading=Infinity is invalid"),
    ('{"type":"command","text":"go north","heading":NaN}', "heading=NaN is invalid"),
    ('{"type":"command","text":["go north"]}', 'text=["go north"] is invalid: give the command'),
    ('{"type":"pause","paused":"no"}', 'paused="no" is invalid: give true or false'),
    ('{"type":"rate","value":true}', "value=true is invalid: give the rate multiplier"),
    ('{"type":"rate","value":-2}', "value=-2 is invalid"),
    ('{"type":"rate"}', "value=null is invalid"),
    ('{"type":"faults","loss":1.5}', "loss=1.5 is invalid: give a probability in [0, 1]"),
    ('{"type":"faults","delay":2.0}', "delay=2.0 is invalid: give a whole number of control"),
    ('{"type":"faults","delay":false}', "delay=false is invalid"),
    ('{"type":"faults","delay":100000}', "delay=100000 is invalid"),
    ('{"type":"command","text":"go north","robot":[1]}',
     'unknown key "robot" in a command message: give text, heading, robots'),
    ('{"type":7}', "unknown message type 7: send one of"),
    ('[1, 2]', "the message is a JSON list: send one JSON object"),
    ("[" * 100_000 + "]" * 100_000, f"the message is 200000 bytes long: send at most {MAX_BYTES}"),
    ("[" * 30_000, f"the message nests arrays and objects more than {MAX_DEPTH} deep"),
    ('{"a":' * 10_000 + "1" + "}" * 10_000, "the message nests arrays and objects more than"),
    (OVERSIZE, f"the message is {len(OVERSIZE)} bytes long: send at most {MAX_BYTES} bytes"),
    ('{"type":"command","text":"go north","robots":[' + "9" * 5000 + "]}",
     "the message is not JSON"),
]


def test_each_malformed_message_gets_one_error_and_the_socket_flies_on():
    session = expert_session()
    with socket_of(page_client(session)) as ws:
        for text, message in BAD_MESSAGES:
            before = [c.text for c in session.commands]
            reply = reply_to(ws, text)
            assert reply["type"] == "error" and reply["message"].startswith(message), reply
            assert [c.text for c in session.commands] == before  # the fleet flies on
            # one reply each: the next one answers the next message, which flies
            reply = reply_to(ws, '{"type": "command", "text": "go west", "robots": [0, 15]}')
            assert reply == {"type": "info", "message": "2 robots: flying 'go west'",
                             "reply": True}
        ws.send_bytes(b"\xff\xfe")  # a binary message: read as UTF-8, not JSON
        while (reply := ws.receive_json()).get("type") == "frame":
            pass
        assert reply["message"].startswith("the message is not JSON")
        assert reply_to(ws, '{"type": "pause", "paused": true}')["message"] == "paused"
    assert session.paused and session.status["text"] == "paused"


def test_the_served_page_prints_its_token_and_refuses_a_foreign_origin(capfd):
    """uvicorn itself: the printed address carries the token; a browser on another origin is
    refused during the handshake, the page's own origin flies."""
    from websockets.exceptions import InvalidStatus
    from websockets.sync.client import connect

    session = expert_session(n=8)
    sock = bind("127.0.0.1", 0)
    port = sock.getsockname()[1]
    guard = guard_for(["127.0.0.1"], port, token=TOKEN)
    server = threading.Thread(target=serve, args=(session, sock, guard), daemon=True,
                              kwargs={"duration": 3.0})
    server.start()
    try:
        url = f"ws://127.0.0.1:{port}/ws?token={TOKEN}"
        deadline = time.time() + 10
        while time.time() < deadline:
            with socket.socket() as probe:
                if probe.connect_ex(("127.0.0.1", port)) == 0:
                    break
            time.sleep(0.05)
        with pytest.raises(InvalidStatus) as refusal:
            connect(url, origin="http://evil.example", open_timeout=5).close()
        assert refusal.value.response.status_code == 403
        with connect(url, origin=f"http://127.0.0.1:{port}", open_timeout=5) as ws:
            ws.send('{"type": "command", "text": "go north"}')
            while (reply := json.loads(ws.recv(timeout=5))).get("type") == "frame":
                pass
        assert reply["message"] == "the fleet: flying 'go north'"
    finally:
        server.join(timeout=10)
        sock.close()
    err = capfd.readouterr().err
    assert f"live: http://127.0.0.1:{port}/?token={TOKEN}\n" in err
    assert "live: refused a websocket from Origin http://evil.example" in err


@pytest.mark.parametrize("host", ["127.0.0.1", "localhost", "::1", "127.0.0.2"])
def test_loopback_hosts_are_served(host):
    assert check_host(host, allow_remote=False) is None


def test_a_non_loopback_host_needs_allow_remote():
    with pytest.raises(ValueError, match=r"host='0.0.0.0' is not a loopback address: .* pass "
                                         "allow_remote=true"):
        check_host("0.0.0.0", allow_remote=False)
    assert check_host("0.0.0.0", allow_remote=True).startswith("warning: serving on 0.0.0.0")


def test_recipe_refuses_a_port_out_of_range_in_one_line():
    proc = subprocess.run([sys.executable, "recipes/live.py", "port=99999"], cwd=ROOT,
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 2
    assert proc.stderr.strip().splitlines() == [
        "error: port=99999 is invalid: give a port in 0..65535 (0 picks a free one)"]


@pytest.mark.parametrize("port", [99999, -1, 8765.5, "abc", True, None])
def test_ports_other_than_whole_numbers_in_range_are_refused(port):
    with pytest.raises(ValueError, match=r"port=.* is invalid: give a port in 0\.\.65535 "):
        check_port(port)
    assert check_port(0) == 0 and check_port(65535) == 65535


def test_recipe_refuses_a_non_loopback_host_in_one_line():
    proc = subprocess.run([sys.executable, "recipes/live.py", "host=0.0.0.0", "port=0"],
                          cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: host='0.0.0.0' is not a loopback")


@pytest.mark.parametrize("expert", ["paper", "neighbour"])
def test_live_config_composes_with_the_expert_group(expert):
    with initialize_config_dir(config_dir=str(ROOT / "recipes/config/flight"), version_base="1.3"):
        cfg = compose(config_name="live", overrides=[f"expert={expert}"])
    assert cfg.expert.name == expert and cfg.n_agents == 256 and cfg.host == "127.0.0.1"
    if expert == "neighbour":
        assert cfg.expert.local_radius == cfg.env.r_c


def test_wheel_ships_the_page(wheel_names):
    names = wheel_names
    for name in ("index.html", "live.js", "live.css"):
        assert f"compass_rl/live/static/{name}" in names
    assert {"compass_rl/live/session.py", "compass_rl/live/messages.py"} <= set(names)


def test_the_manual_live_commands_compose():
    """Every ``python recipes/live.py`` line of the manual names keys live.yaml has (the
    expert's line is run in a real browser by tests/test_live_browser.py)."""
    from conftest import manual_text

    lines = [l for l in manual_text().splitlines() if l.startswith("python recipes/live.py")]
    assert len(lines) >= 2
    for line in lines:
        with initialize_config_dir(config_dir=str(ROOT / "recipes/config/flight"),
                                   version_base="1.3"):
            cfg = compose(config_name="live", overrides=line.split("#")[0].split()[2:])
        assert cfg.n_agents == 256 and (cfg.policy == "expert" or cfg.checkpoint)

"""recipes/live.py in a real browser: the system's headless Chromium opens the page, types
commands into its text box, drags a selection box, and reads the page's own state and a
screenshot. Nothing is stubbed: the server flies the fleet in its own process."""

import contextlib
import json
import os
import re
import shlex
import signal
import subprocess
import sys
import threading
import time

import pytest
from browser import Chromium, find_chromium, session_pids
from recipe_runs import ROOT, recipe_args, run

from compass_rl.envs.builders import make_schedule
from compass_rl.errors import one_line

PNG = b"\x89PNG\r\n\x1a\n"


class LiveServer:
    """``recipes/live.py`` in its own session, on a free loopback port."""

    def __init__(self, args: list[str]):
        self.proc = subprocess.Popen([sys.executable, *args, "port=0", "progress=false"],
                                     cwd=ROOT, stdin=subprocess.DEVNULL, stdout=subprocess.PIPE,
                                     stderr=subprocess.PIPE, text=True, start_new_session=True)
        self.log: list[str] = []
        self.url = None
        deadline = time.time() + 300
        for line in self.proc.stderr:
            self.log.append(line)
            found = re.fullmatch(r"live: (http://127\.0\.0\.1:\d+/\?token=[\w-]+)\n", line)
            if found:
                self.url = found.group(1)
                break
            if time.time() > deadline:
                break
        if self.url is None:
            self.stop()
            raise RuntimeError("live.py printed no address: " + "".join(self.log)[-3000:])
        threading.Thread(target=lambda: self.log.extend(self.proc.stderr), daemon=True).start()

    def stop(self) -> int:
        """SIGTERM, as a person's Ctrl-C; the exit status."""
        if self.proc.poll() is None:
            os.killpg(self.proc.pid, signal.SIGTERM)
        try:
            return self.proc.wait(timeout=60)
        except subprocess.TimeoutExpired:
            os.killpg(self.proc.pid, signal.SIGKILL)
            self.proc.wait()
            return -9


def docs_command() -> list[str]:
    """The expert's command in docs/live.md, as arguments."""
    text = (ROOT / "docs" / "live.md").read_text()
    line = next(l for l in text.splitlines()
                if l.startswith("python recipes/live.py policy=expert"))
    return shlex.split(line)[1:]


def send(page, text: str) -> None:
    page.type_text("#command", text)
    page.press_enter()


def refusal(text: str) -> str:
    with pytest.raises(ValueError) as refused:
        make_schedule(command=text)
    return one_line(refused.value)


@contextlib.contextmanager
def live_page(tmp_path, args: list[str]):
    """The server, a browser and its page on the server's address; afterwards both are
    stopped and no process of either is left behind."""
    server = LiveServer(args)
    browser = Chromium(tmp_path / "profile")
    try:
        with browser:
            page = browser.open(server.url)
            yield page
            page.close()
    finally:
        status = server.stop()
    assert status == 0, "".join(server.log)[-3000:]
    for name, sid in (("server", server.proc.pid), ("browser", browser.proc.pid)):
        deadline = time.time() + 10  # helpers (multiprocessing's resource tracker) follow
        while session_pids(sid) and time.time() < deadline:
            time.sleep(0.2)
        assert session_pids(sid) == [], f"processes of the {name} left behind"


@pytest.mark.slow
def test_the_page_steers_256_experts_in_a_real_browser(tmp_path):
    find_chromium()  # fails, saying how to install it, where there is no Chromium
    with live_page(tmp_path, [*docs_command(), "command=go north"]) as page:
        page.wait_for("liveState.frames > 3 && liveState.frame.n === 256", what="frames")
        send(page, "go east")
        page.wait_for("liveState.comHeading !== null && Math.abs(liveState.comHeading - 90) < 20",
                      timeout=20, what="the COM velocity to turn east")
        page.wait_for("liveState.message === \"the fleet: flying 'go east'\"", what="the reply")
        shot = page.screenshot(tmp_path / "east.png").read_bytes()
        assert shot.startswith(PNG) and len(shot) > 10_000
        # a group: drag a box over the left of the fleet, command it alone
        width = page.evaluate("document.getElementById('fleet').clientWidth")
        height = page.evaluate("document.getElementById('fleet').clientHeight")
        page.drag((5, 5), (width / 2, height - 5))
        selected = page.wait_for("liveState.selected.length", what="a selection")
        assert 0 < selected < 256
        send(page, "go south")
        groups = page.wait_for("liveState.frame.groups.length === 2 && liveState.frame.groups",
                               what="two commands in flight")
        assert {g["command"]: g["robots"] for g in groups} == {"go east": 256 - selected,
                                                                "go south": selected}
        page.evaluate("document.getElementById('clear-selection').click()")
        # stop: the robots slow down
        send(page, "stop")
        page.wait_for("liveState.frame.groups.length === 1 && liveState.meanSpeed < 1.0",
                      timeout=20, what="the fleet to slow down")
        # a refusal is fly.py's one line, shown in the page; the flight goes on
        expected = refusal("do a barrel roll")
        send(page, "do a barrel roll")
        page.wait_for(f"liveState.message === {json.dumps(expected)} && "
                      "liveState.messageLevel === 'error'",
                      what="the refusal")
        assert page.evaluate("document.getElementById('message').textContent") == expected
        frames = page.evaluate("liveState.frames")
        time.sleep(1.0)
        assert page.evaluate("liveState.frames") > frames + 3
        readouts = page.evaluate("liveState.frame")
        assert readouts["fragments"] >= 1 and readouts["control_hz"] > 5
        assert readouts["faults"]["available"] is False


@pytest.mark.slow
def test_the_page_steers_a_trained_checkpoint_with_a_new_command(tmp_path):
    find_chromium()
    proc = run(recipe_args(tmp_path / "run", tmp_path / "traces", "stage=language",
                           "train.epochs=1"))
    assert proc.returncode == 0, proc.stderr[-3000:]
    ckpt = tmp_path / "run" / "checkpoints" / "last.pt"
    with live_page(tmp_path, ["recipes/live.py", f"checkpoint={ckpt}", "n_agents=16"]) as page:
        page.wait_for("liveState.frames > 3", what="frames")
        assert page.evaluate("liveState.frame.policy") == "language-mast"
        page.type_text("#heading", "200")
        send(page, "head for the hills")  # free text: its programs are encoded in flight
        page.wait_for("liveState.message === \"the fleet: flying 'head for the hills'\"",
                      timeout=120, what="the new command's programs")
        assert page.evaluate("liveState.frame.groups[0].heading") == 200
        # the MAST backbone takes message faults
        page.evaluate("document.getElementById('loss').value = '0.2'")
        page.evaluate("document.getElementById('faults-apply').click()")
        page.wait_for("liveState.frame.faults.loss === 0.2", what="the faults to apply")
        frames = page.evaluate("liveState.frames")
        time.sleep(1.0)
        assert page.evaluate("liveState.frames") > frames + 3

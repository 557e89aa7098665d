"""Every bad input refused in one line before work starts, and nothing written lost."""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from compass_rl.errors import ConfigError
from compass_rl.inputs import finite, flight_bytes, seed, whole
from compass_rl.io import staged_folder

ROOT = Path(__file__).resolve().parents[1]


def _recipe(*args, stdin=None, timeout=300):
    return subprocess.run([sys.executable, *args], capture_output=True, text=True, cwd=ROOT,
                          timeout=timeout, input=stdin)


def _fly(out_dir, *args):
    return _recipe("recipes/fly.py", "policy=expert", "n_agents=8", "duration=1",
                   "settle_window=1", "progress=false", f"out_dir={out_dir}", *args)


def _one_line_refusal(proc, message):
    assert proc.returncode == 2, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: "), proc.stderr
    assert message in lines[0], lines[0]
    assert proc.stdout == ""


@pytest.mark.parametrize("value, kwargs, message", [
    (True, {}, "n=True is invalid: give a whole number from 1"),
    (1.5, {}, "n=1.5 is invalid"),
    ("3", {}, "n='3' is invalid"),
    (0, {}, "from 1"),
    (70000, {"low": 0, "high": 65535}, "in 0..65535"),
])
def test_whole_refuses_bools_fractions_text_and_range(value, kwargs, message):
    with pytest.raises(ConfigError, match=message.replace("(", r"\(").replace(".", r"\.")):
        whole(value, "n", **kwargs)


@pytest.mark.parametrize("value", [float("nan"), float("inf"), -1.0, 0, True, "1"])
def test_finite_refuses_nan_infinities_bools_text_and_range(value):
    with pytest.raises(ConfigError, match="give a finite number > 0"):
        finite(value, "duration", above=0)


def test_accepted_values_come_back_typed():
    assert whole(4.0, "n") == 4 and finite(3, "d", above=0) == 3.0 and seed(0) == 0
    assert finite(None, "speed", none_ok=True) is None
    assert flight_bytes(10, 2, 5) == flight_bytes(20, 1, 5)


def test_a_staged_folder_replaces_only_when_finished(tmp_path):
    out = tmp_path / "flight"
    out.mkdir()
    (out / "metrics.json").write_text("old")
    (out / "flight.gif").write_text("old gif")
    (out / "notes.txt").write_text("the user's")
    with pytest.raises(RuntimeError):
        with staged_folder(out, replaces=("metrics.json", "flight.gif")) as stage:
            (stage / "metrics.json").write_text("new")
            raise RuntimeError("the flight failed")
    assert (out / "metrics.json").read_text() == "old" and (out / "flight.gif").exists()
    with staged_folder(out, replaces=("metrics.json", "flight.gif")) as stage:
        (stage / "metrics.json").write_text("new")
    assert (out / "metrics.json").read_text() == "new"
    assert not (out / "flight.gif").exists()  # the old flight's, not written by the new one
    assert (out / "notes.txt").read_text() == "the user's"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["flight"]


def test_a_staging_folder_a_killed_run_left_is_removed(tmp_path):
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    stale = tmp_path / f".flight.partial-{dead.pid}-abc"
    stale.mkdir()
    with staged_folder(tmp_path / "flight") as stage:
        (stage / "metrics.json").write_text("{}")
    assert not stale.exists() and (tmp_path / "flight" / "metrics.json").exists()


@pytest.mark.parametrize("override, message", [
    ("duration=1e309", "duration=inf is invalid: give a finite number > 0 [s]"),
    ("duration=nan", "duration=nan is invalid"),
    ("n_agents=true", "n_agents=True is invalid: give a whole number from 1"),
    ("settle_window=-1", "settle_window=-1 is invalid: give a finite number > 0 [s]"),
    ("settle_window=0", "settle_window=0 is invalid"),
    ("seed=-1", "seed=-1 is invalid: give a whole number in 0..4294967295"),
    ("switch_at=nan", "switch_at=nan is invalid"),
    ("n_agents=100000000", "needs about 614 GiB of memory"),
    ("n_agent=64", "unknown key n_agent: did you mean n_agents?"),
    ("+n_agent=64", "the + adds a key, and n_agent is read by no code: did you mean n_agents?"),
    ("+n_agents=64", "n_agents is already in the config: drop the +"),
    ("expert=nope", "expert=nope is unknown: choose expert= one of neighbour, paper"),
    ("env.r_cc=3", "unknown key env.r_cc: did you mean env.r_c?"),
])
def test_a_bad_setting_is_one_line_and_the_flight_before_is_kept(tmp_path, override, message):
    out = tmp_path / "flight"
    out.mkdir()
    (out / "metrics.json").write_text("the earlier flight")
    proc = _fly(out, "overwrite=true", override)
    _one_line_refusal(proc, message)
    assert sorted(p.name for p in out.iterdir()) == ["metrics.json"]
    assert (out / "metrics.json").read_text() == "the earlier flight"


def test_misspelt_keys_are_refused_before_torch_is_imported(tmp_path):
    proc = _recipe("-X", "importtime", "recipes/fly.py", "n_agent=64", f"out_dir={tmp_path}/x")
    assert "unknown key n_agent" in proc.stderr
    assert " torch\n" not in proc.stderr and "| torch" not in proc.stderr.replace("  ", " ")
    assert not (tmp_path / "x").exists()


def test_a_refused_flight_creates_no_folder(tmp_path):
    for args in (("command=do not go north",), ("n_agents=0",)):
        _one_line_refusal(_fly(tmp_path / "new", *args), "invalid" if "n_agents" in args[0]
                          else "ambiguous")
        assert not (tmp_path / "new").exists()


def test_a_binary_command_file_is_named(tmp_path):
    path = tmp_path / "command.bin"
    path.write_bytes(b"\xff\xfe\x00go")
    _one_line_refusal(_fly(tmp_path / "out", f"command_file={path}"),
                      f"command_file '{path}' is not UTF-8 text (byte 0 is 0xff)")


def test_stdout_is_exactly_the_metrics_json(tmp_path):
    proc = _fly(tmp_path / "out")
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.count("\n") == 1
    summary = json.loads(proc.stdout)
    assert summary["n_agents"] == 8
    assert "wrote" in proc.stderr


def test_help_lists_each_key_with_its_comment_and_hides_internal_groups():
    proc = _recipe("recipes/fly.py", "--help")
    assert proc.returncode == 0, proc.stderr
    out = proc.stdout
    assert "  n_agents=64\n      robots per fleet" in out
    assert "  expert=paper\n" in out and "options: neighbour | paper" in out
    assert "  env.r_c=4.0\n      communication radius" in out
    assert "compass_schema" not in out and "\n  hydra" not in out
    assert "base" not in out.split("keys:")[0]
    train = _recipe("recipes/dagger_bc.py", "--help").stdout
    assert "  train.epochs=" in train and "  engine=gemma3-270m" in train


def test_a_flight_killed_while_it_writes_leaves_the_one_before_intact(tmp_path):
    out = tmp_path / "flight"
    assert _fly(out).returncode == 0
    before = {p.name: p.read_bytes() for p in out.iterdir()}
    proc = subprocess.Popen([sys.executable, "recipes/fly.py", "policy=expert", "n_agents=64",
                             "duration=30", "settle_window=5", "animate=true", "progress=false",
                             f"out_dir={out}", "overwrite=true"], cwd=ROOT,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    staging = None
    deadline = time.time() + 240
    while time.time() < deadline and proc.poll() is None:  # kill it once it writes files
        staged = [p for p in tmp_path.glob(".flight.partial-*/*")]
        if staged:
            staging = staged[0].parent
            break
        time.sleep(0.05)
    assert staging is not None, "the flight never wrote into its staging folder"
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    assert {p.name: p.read_bytes() for p in out.iterdir()} == before
    assert _fly(out, "overwrite=true").returncode == 0  # the next flight clears the leftovers
    assert not staging.exists()


def test_a_resume_over_a_corrupt_log_is_refused_naming_the_file(tmp_path):
    from compass_rl.training.runs import check_scalar_logs

    log = tmp_path / "logs" / "scalars" / "train" / "lr.csv"
    log.parent.mkdir(parents=True)
    log.write_text("1,0.001\n")
    check_scalar_logs(tmp_path)
    log.write_bytes(b"1,0.001\n\xff\xd8\x00garbage")
    with pytest.raises(ConfigError, match=f"{log} is not a readable log .*delete or repair it"):
        check_scalar_logs(tmp_path)


def test_a_sweep_flies_each_job_into_its_own_folder_and_prints_each_result(tmp_path):
    proc = _recipe("recipes/fly.py", "-m", "policy=expert", "n_agents=8,16", "duration=1",
                   "settle_window=1", "progress=false", f"out_dir={tmp_path}")
    assert proc.returncode == 0, proc.stderr
    assert [json.loads(line)["n_agents"] for line in proc.stdout.splitlines()] == [8, 16]
    for job in ("0", "1"):
        assert (tmp_path / job / "metrics.json").is_file()


def test_hydras_own_printouts_stay_on_stdout():
    proc = _recipe("recipes/fly.py", "--cfg", "job")
    assert proc.returncode == 0 and "n_agents: 64" in proc.stdout

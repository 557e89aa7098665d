"""Run folders survive kills and bad files, refusals change nothing, nothing is unpickled."""

import csv
import hashlib
import math
import os
import pickle
import random
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch
from tensordict import TensorDict

from compass_rl.checkpoint import (RunCheckpoints, check_buffer, load_buffer, load_checkpoint,
                                   save_buffer, save_checkpoint)
from compass_rl.training.dagger import make_buffer
from compass_rl.errors import CheckpointError
from compass_rl.training.runs import plan_resumed_schedule, resume_changes

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))
from recipe_runs import recipe_args, run  # noqa: E402


class _Marker:
    """Unpickling this creates the file at ``path``: proof that a pickle ran."""

    def __init__(self, path):
        self.path = str(path)

    def __reduce__(self):
        return (Path.touch, (Path(self.path),))


def plant_pickles(folder: Path, marker: Path) -> None:
    for name in ("prefetch.pkl", "N8.pkl", "state.pkl"):
        (folder / name).write_bytes(pickle.dumps(_Marker(marker)))


def folder_hash(folder: Path) -> str:
    h = hashlib.sha256()
    for p in sorted(folder.rglob("*")):
        h.update(str(p.relative_to(folder)).encode())
        if p.is_file():
            h.update(p.read_bytes())
    return h.hexdigest()


def one_error_line(proc) -> str:
    assert proc.returncode == 2, (proc.returncode, proc.stderr[-2000:])
    assert "Traceback" not in proc.stderr, proc.stderr[-2000:]
    lines = [l for l in proc.stderr.splitlines() if l.startswith("error: ")]
    assert len(lines) == 1, proc.stderr[-2000:]
    return lines[0]


def _steps(n):
    return TensorDict({"agents": TensorDict({"observation": torch.randn(n, 4, 5)}, [n, 4]),
                       "traj_id": torch.arange(n) // 3, "flag": torch.arange(n) % 2 == 0}, [n])


@pytest.mark.parametrize("written,capacity", [(7, 10), (13, 10)])  # part full, wrapped
def test_a_saved_buffer_reloads_exactly_and_samples_the_same(tmp_path, written, capacity):
    source = make_buffer(capacity=capacity, slice_steps=1, batch_slices=4,
                         scratch_dir=tmp_path / "a")
    source.extend(_steps(written))
    path = save_buffer(source, tmp_path / "N4.safetensors")
    check_buffer(path)
    copy = make_buffer(capacity=capacity, slice_steps=1, batch_slices=4, scratch_dir=tmp_path / "b")
    load_buffer(copy, path)
    assert copy.writer.state_dict() == source.writer.state_dict()
    n = len(source.storage)
    assert len(copy.storage) == n and (copy.storage[:n] == source.storage[:n]).all()
    torch.manual_seed(3)
    a = source.sample()
    torch.manual_seed(3)
    assert (copy.sample() == a).all()


@pytest.mark.parametrize("content", [b"", b"PK\x03\x04 truncated", os.urandom(256),
                                     b"epoch: 3\npolicy: mast\n", "pickle", "tensor", "truncated"])
def test_a_file_that_is_not_a_checkpoint_is_refused_in_one_line(tmp_path, content):
    path = tmp_path / "last.pt"
    marker = tmp_path / "ran"
    if content == "pickle":
        path.write_bytes(pickle.dumps({"policy": _Marker(marker)}))
    elif content == "tensor":  # a torch file, but not a compass_rl checkpoint
        torch.save(torch.ones(3), path)
    elif content == "truncated":
        save_checkpoint(path, {"policy": {"w": torch.ones(1000)}, "epoch": 1})
        path.write_bytes(path.read_bytes()[:700])
    else:
        path.write_bytes(content)
    with pytest.raises(CheckpointError) as err:
        load_checkpoint(path)
    message = str(err.value)
    assert str(path) in message and "\n" not in message and "weights_only=False" not in message
    assert not marker.exists()


def test_resume_changes_name_every_setting_but_the_ones_it_may_change():
    saved = {"train": {"lr": 1e-3, "epochs": 4}, "resume": False, "logger": {"backend": "csv"},
             "policy": {"hidden": 32}}
    now = {"train": {"lr": 1e12, "epochs": 6}, "resume": True, "logger": {"backend": "none"},
           "policy": {"hidden": 32, "extra": 1}}
    assert resume_changes(saved, now) == ["policy.extra: None -> 1", "train.lr: 0.001 -> 1000000000000.0"]


@pytest.mark.parametrize("done", [20, 40])  # mid-run, finished
def test_a_longer_schedule_on_resume_follows_the_cosine_over_the_new_total(done):
    w = torch.nn.Parameter(torch.ones(1))
    opt = torch.optim.AdamW([w], lr=1.0)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=40)
    for _ in range(done):  # of 4 epochs x 10 updates
        opt.step(), sched.step()
    plan_resumed_schedule(opt, sched, done=done, total=60)
    lrs = [opt.param_groups[0]["lr"]]
    for _ in range(60 - done):
        opt.step(), sched.step()
        lrs.append(opt.param_groups[0]["lr"])
    assert lrs[0] == pytest.approx(0.5 * (1 + math.cos(math.pi * done / 60)))  # the new curve
    assert all(b <= a + 1e-12 for a, b in zip(lrs, lrs[1:])) and lrs[-1] == pytest.approx(0)


# ------------------------------------------------------------------ through the recipe

COMMON = ("stage=language", "checkpoint.every=1", "eval.every=1")


@pytest.fixture(scope="module")
def finished(tmp_path_factory):
    """A 3-epoch tiny run with a checkpoint per epoch, and a copy of its final weights."""
    tmp = tmp_path_factory.mktemp("finished")
    proc = run(recipe_args(tmp / "run", tmp / "traces", *COMMON, "train.epochs=3"))
    assert proc.returncode == 0, proc.stderr[-3000:]
    return tmp


@pytest.mark.slow
def test_refused_commands_change_nothing_in_the_run_folder(finished, tmp_path):
    folder = finished / "run"
    before = folder_hash(folder)
    again = run(recipe_args(folder, finished / "traces", *COMMON, "train.epochs=3"))
    assert "resume=true" in one_error_line(again)
    lr = run(recipe_args(folder, finished / "traces", *COMMON, "train.epochs=3", "resume=true",
                         "train.lr=1e12"))
    assert "train.lr: 0.001 -> 1000000000000.0" in one_error_line(lr)
    fewer = run(recipe_args(folder, finished / "traces", *COMMON, "train.epochs=2", "resume=true"))
    assert "below the 3 epochs" in one_error_line(fewer)
    assert folder_hash(folder) == before
    zero = run(recipe_args(tmp_path / "zero", finished / "traces", *COMMON, "train.epochs=0"))
    assert "train.epochs=0" in one_error_line(zero)
    assert not any((tmp_path / "zero").rglob("*")), "a refused run wrote into its folder"


def _copy_run(src: Path, dst: Path) -> Path:
    subprocess.run(["cp", "-a", str(src), str(dst)], check=True)
    return dst


@pytest.mark.slow
def test_a_truncated_last_checkpoint_falls_back_to_the_previous_one(finished, tmp_path):
    folder = _copy_run(finished / "run", tmp_path / "run")
    last = folder / "checkpoints" / "last.pt"
    final = load_checkpoint(last)["policy"]
    last.write_bytes(last.read_bytes()[:1000])
    marker = tmp_path / "ran"
    for buffers in (folder / "checkpoints").glob("buffer-*/rank0"):
        plant_pickles(buffers, marker)
    proc = run(recipe_args(folder, finished / "traces", *COMMON, "train.epochs=3", "resume=true"))
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "resuming from" in proc.stderr and "previous.pt at epoch 2 (1 epoch(s) trained again)" \
        in proc.stderr
    assert not marker.exists(), "a pickle in the run folder was unpickled"
    again = load_checkpoint(last)["policy"]
    assert all(torch.equal(final[k], again[k]) for k in final), "the retrained epoch differs"


@pytest.mark.slow
def test_more_epochs_on_resume_never_raise_the_learning_rate_again(finished, tmp_path):
    folder = _copy_run(finished / "run", tmp_path / "run")
    (folder / "checkpoints" / "last.pt").unlink()  # back to epoch 2 of 3
    proc = run(recipe_args(folder, finished / "traces", *COMMON, "train.epochs=5", "resume=true"))
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "the cosine schedule now spans 15 updates (was 9)" in proc.stderr
    with open(folder / "logs" / "scalars" / "train" / "lr.csv") as f:
        rows = [r for r in csv.reader(f) if r and r[0].replace(".", "").isdigit()]
    by_step = {}
    for row in rows:  # the retrained epoch is logged twice; the newest value counts
        by_step[int(float(row[0]))] = float(row[1])
    after = [by_step[s] for s in sorted(by_step) if s > 6]  # from the resume on
    assert len(after) == 3 and all(b <= a for a, b in zip(after, after[1:])), by_step
    assert after[-1] == pytest.approx(0, abs=1e-12)
    assert load_checkpoint(folder / "checkpoints" / "last.pt")["epoch"] == 5


@pytest.mark.slow
def test_a_checkpoint_that_is_no_checkpoint_gives_one_line_in_every_recipe(tmp_path):
    bad = tmp_path / "bad.pt"
    bad.write_bytes(os.urandom(512))
    fly = run([sys.executable, "recipes/fly.py", f"checkpoint={bad}", "command=go east",
               "n_agents=8", "duration=1", "progress=false", f"out_dir={tmp_path / 'fly'}"])
    assert str(bad) in one_error_line(fly)
    start = run(recipe_args(tmp_path / "run", tmp_path / "traces", "stage=loop",
                            f"init_from={bad}", "train.epochs=1"))
    assert str(bad) in one_error_line(start)


def _checkpointed_epoch(last: Path) -> int:
    try:
        return load_checkpoint(last)["epoch"]
    except (FileNotFoundError, CheckpointError):
        return 0


@pytest.mark.slow
def test_a_run_killed_at_five_random_points_ends_as_an_uninterrupted_one(tmp_path):
    """Each kill lands at a random instant of a random epoch: after the run has checkpointed
    a randomly drawn epoch, a random 0-1 s later (within the next epoch's collection,
    update or checkpoint write)."""
    common = (*COMMON, "train.epochs=8")
    whole = run(recipe_args(tmp_path / "whole", tmp_path / "traces", *common))
    assert whole.returncode == 0, whole.stderr[-3000:]
    rng = random.Random(0)
    folder = tmp_path / "killed"
    last = RunCheckpoints(folder / "checkpoints").last
    targets = sorted(rng.sample(range(1, 7), 5))  # the epochs after which the kills land
    reached = []
    for target in targets:
        proc = subprocess.Popen(recipe_args(folder, tmp_path / "traces", *common, "resume=true"),
                                cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        deadline = time.time() + 600
        while _checkpointed_epoch(last) < target and proc.poll() is None \
                and time.time() < deadline:
            time.sleep(0.1)
        time.sleep(rng.uniform(0.0, 1.0))
        assert proc.poll() is None, "the run ended before it could be killed"
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait()
        reached.append(_checkpointed_epoch(last))
    final = run(recipe_args(folder, tmp_path / "traces", *common, "resume=true"))
    assert final.returncode == 0, final.stderr[-3000:]
    print(f"killed at checkpointed epochs {reached} of 8")
    a = load_checkpoint(tmp_path / "whole/checkpoints/last.pt")["policy"]
    b = load_checkpoint(last)["policy"]
    assert all(torch.equal(a[k], b[k]) for k in a), "the killed run's weights differ"


@pytest.mark.slow
def test_a_sweep_gives_each_job_its_own_run_folder(tmp_path):
    args = recipe_args(tmp_path / "sweep", tmp_path / "traces", "stage=oracle", "train.epochs=1",
                       "train.lr=1e-3,3e-4")
    proc = run([args[0], args[1], "-m", *args[2:]])
    assert proc.returncode == 0, proc.stderr[-3000:]
    lrs = [load_checkpoint(tmp_path / "sweep" / job / "checkpoints" / "last.pt")["config"]
           ["train"]["lr"] for job in ("0", "1")]
    assert lrs == [1e-3, 3e-4]


@pytest.mark.parametrize("content", ['{"engine": {"name": "ti', "", "[1, 2]"])
def test_an_unreadable_trace_manifest_is_named_in_one_line(tmp_path, content):
    from compass_rl.errors import ConfigError
    from compass_rl.language.traces import TraceStore

    (tmp_path / "manifest.json").write_text(content)
    with pytest.raises(ConfigError) as err:
        TraceStore(tmp_path, engine={"name": "tiny"})
    assert str(tmp_path / "manifest.json") in str(err.value) and "\n" not in str(err.value)


@pytest.mark.slow
def test_a_resumed_run_continues_its_wandb_run(tmp_path):
    """logger.backend=wandb (offline): the run id is kept in the checkpoint and a resume
    logs into the same run."""
    out = tmp_path / "run"
    base = [a for a in recipe_args(out, tmp_path / "traces", "stage=oracle")
            if a != "logger.backend=csv"] + ["logger.backend=wandb"]
    env = {**os.environ, "WANDB_MODE": "offline", "WANDB_SILENT": "true"}
    for extra in (["train.epochs=1"], ["train.epochs=2", "resume=true"]):
        proc = subprocess.run(base + extra, cwd=ROOT, capture_output=True, text=True,
                              timeout=600, env=env)
        assert proc.returncode == 0, proc.stderr[-3000:]
    ids = [load_checkpoint(out / "checkpoints" / name)["wandb_run_id"]
           for name in ("previous.pt", "last.pt")]
    assert ids[0] and ids[0] == ids[1]
    runs = list((out / "wandb").glob("offline-run-*"))
    assert runs and all(r.name.endswith(ids[0]) for r in runs)

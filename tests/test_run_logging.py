"""A finished run hands its logger the curves, the test flight's figure and GIF, and the test
metrics (wandb: images, video and run summary; csv: logs/media and logs/summary.json); the
flight GIF has one frame per ``every`` states at the figure's size."""

import json
import os
import struct
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from compass_rl.evaluation.metrics import Trajectory
from compass_rl.evaluation.plots import flight_animation

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))
from recipe_runs import recipe_args  # noqa: E402


def wandb_records(run_folder: Path) -> list:
    """The records of an offline wandb run's transaction log (``run-<id>.wandb``): wandb
    writes no ``wandb-summary.json`` offline, its summary lives only there. The log is in
    LevelDB's log format (32 KiB blocks of records, each a 7-byte header: CRC, length, type
    full/first/middle/last) after a 7-byte file header; each record is a protobuf
    ``wandb.proto.wandb_internal_pb2.Record``."""
    from wandb.proto import wandb_internal_pb2

    (path,) = run_folder.glob("run-*.wandb")
    data = path.read_bytes()
    ident, magic, version = struct.unpack("<4sHB", data[:7])
    assert (ident, magic, version) == (b":W&B", 0xBEE1, 0), (ident, magic, version)
    records, pending, pos = [], b"", 7
    while pos + 7 <= len(data):
        left = 32768 - pos % 32768
        if left < 7:  # a block's tail too short for a header is padding
            pos += left
            continue
        _, length, kind = struct.unpack("<IHB", data[pos:pos + 7])
        if kind == 0:  # zeros: the rest of the block is padding
            pos += left
            continue
        pending += data[pos + 7:pos + 7 + length]
        pos += 7 + length
        if kind in (1, 4):  # full, last
            record = wandb_internal_pb2.Record()
            record.ParseFromString(pending)
            records.append(record)
            pending = b""
    return records


def wandb_summary(records) -> dict:
    """The run summary the records leave (top-level keys; nested ones joined by '.')."""
    summary = {}
    for r in records:
        if r.WhichOneof("record_type") == "summary":
            for item in r.summary.update:
                summary[item.key or ".".join(item.nested_key)] = json.loads(item.value_json)
    return summary


def _trajectory(states=21, n=8, seed=0) -> Trajectory:
    rng = np.random.default_rng(seed)
    vel = rng.normal(0, 1, (states, n, 2)) + [3.0, 0.0]
    pos = rng.uniform(0, 6, (1, n, 2)) + np.cumsum(vel * 0.1, axis=0)
    heading = np.full(states, 90.0)
    speed = np.full(states, 3.0)
    heading[-5:], speed[-5:] = np.nan, 0.0  # the last states: stop
    return Trajectory(pos=pos, vel=vel, target_heading=heading, target_speed=speed, dt=0.1)


def test_the_flight_gif_has_a_frame_per_every_states_at_the_figure_size(tmp_path, capsys):
    path = flight_animation(_trajectory(), tmp_path / "flight.gif", title="go east", every=2,
                            progress=True)
    assert "animating" in capsys.readouterr().err  # the tqdm bar
    assert sorted(p.name for p in tmp_path.iterdir()) == ["flight.gif"]  # no temp file left
    with Image.open(path) as gif:
        assert gif.n_frames == 11 and gif.size == (600, 600)  # 21 states, one frame per 2
        assert gif.info["duration"] == 100 and gif.info["loop"] == 0
        frames = []
        for k in (0, 10):
            gif.seek(k)
            frames.append(np.asarray(gif.convert("RGB")).astype(int))
    red = (frames[1][..., 0] > 200) & (frames[1][..., 1] < 80) & (frames[1][..., 2] < 80)
    assert red.sum() > 20, "no centre-of-mass path"
    assert (np.abs(frames[0] - frames[1]).sum(-1) > 0).sum() > 100, "the fleet does not move"


def _media(folder: Path) -> dict:
    from compass_rl.evaluation.plots import save_figure, training_curves

    curves = save_figure(training_curves({"train/loss": [(1, 2.0), (2, 1.0)]}),
                         folder / "training_curves.png")
    gif = flight_animation(_trajectory(states=5), folder / "test_flight.gif", progress=False)
    return {"training_curves": curves, "test_flight_animation": gif}


METRICS = {"stage": "oracle", "heading_error_deg": 12.5, "fragments": 1,
           "by_class": {"plain": {"heading_error_deg": 3.0, "fragments": 1}},
           "heading_error_ci95": [1.0, 2.0]}


def test_the_csv_logger_gets_the_media_and_a_summary_beside_its_scalars(tmp_path):
    from compass_rl.training.parts import ScalarLog, make_logger

    scalars = ScalarLog(make_logger("csv", out_dir=tmp_path, project="p"))
    scalars({"train/loss": 1.0}, 1)
    scalars.log_final(media=_media(tmp_path), metrics=METRICS, checkpoint=None)
    scalars.close()
    logs = tmp_path / "logs"
    assert (logs / "scalars" / "train" / "loss.csv").is_file()
    assert sorted(p.name for p in (logs / "media").iterdir()) == ["test_flight.gif",
                                                                  "training_curves.png"]
    assert json.loads((logs / "summary.json").read_text()) == METRICS


def test_the_wandb_logger_gets_images_video_summary_and_the_checkpoint(tmp_path, monkeypatch):
    import wandb

    from compass_rl.training.parts import ScalarLog, logger_run_id, make_logger

    for name, value in {"WANDB_MODE": "offline", "WANDB_SILENT": "true",
                        "WANDB_DATA_DIR": str(tmp_path / "data"),
                        "WANDB_CACHE_DIR": str(tmp_path / "cache"),
                        "WANDB_CONFIG_DIR": str(tmp_path / "config")}.items():
        monkeypatch.setenv(name, value)
    checkpoint = tmp_path / "last.pt"
    checkpoint.write_bytes(b"weights")
    scalars = ScalarLog(make_logger("wandb", out_dir=tmp_path / "run", project="p"))
    try:
        run_id = logger_run_id(scalars.logger)
        scalars.log_final(media=_media(tmp_path), metrics=METRICS, checkpoint=checkpoint)
        scalars.close()
    finally:
        wandb.teardown()
    (run,) = (tmp_path / "run" / "wandb").glob(f"offline-run-*-{run_id}")
    files = run / "files" / "media"
    assert [p.name.rsplit("_", 2)[0] for p in (files / "images" / "final").iterdir()] == \
        ["training_curves"]
    assert [p.name.rsplit("_", 2)[0] for p in (files / "videos" / "final").iterdir()] == \
        ["test_flight_animation"]
    records = wandb_records(run)
    summary = wandb_summary(records)
    assert summary["test/heading_error_deg"] == 12.5
    assert summary["test/by_class/plain/heading_error_deg"] == 3.0
    assert summary["test/heading_error_ci95"] == [1.0, 2.0]
    (artifact,) = [r.artifact for r in records if r.WhichOneof("record_type") == "artifact"]
    assert artifact.type == "model" and [c.path for c in artifact.manifest.contents] == ["last.pt"]


# ------------------------------------------------------------------ through the recipe

def _tiny_run(tmp_path, backend: str, *extra):
    args = [a for a in recipe_args(tmp_path / "run", tmp_path / "traces", "stage=oracle",
                                   "train.epochs=1", *extra)
            if a != "logger.backend=csv"] + [f"logger.backend={backend}"]
    env = {**os.environ, "WANDB_MODE": "offline",  # wandb's own lines too go to stderr
           "WANDB_DATA_DIR": str(tmp_path / "wandb-data"),
           "WANDB_CACHE_DIR": str(tmp_path / "wandb-cache"),
           "WANDB_CONFIG_DIR": str(tmp_path / "wandb-config")}
    proc = subprocess.run(args, cwd=ROOT, capture_output=True, text=True, timeout=600, env=env)
    assert proc.returncode == 0, proc.stderr[-3000:]
    out = tmp_path / "run"
    for name in ("training_curves.png", "test_flight.png", "test_flight.gif"):
        assert (out / name).stat().st_size > 1000, name
    summary = json.loads((out / "metrics.json").read_text())["summary"]
    assert proc.stdout.count("\n") == 1 and json.loads(proc.stdout) == summary  # stdout: the result
    return out, summary


@pytest.mark.slow
def test_a_wandb_training_run_holds_its_figures_gif_and_test_metrics(tmp_path):
    out, summary = _tiny_run(tmp_path, "wandb", "logger.checkpoint_artifact=true")
    (run,) = (out / "wandb").glob("offline-run-*")
    media = run / "files" / "media"
    images = sorted(p.name.rsplit("_", 2)[0] for p in (media / "images" / "final").iterdir())
    assert images == ["test_flight", "training_curves"]
    (gif,) = (media / "videos" / "final").iterdir()
    assert gif.name.startswith("test_flight_animation_") and gif.suffix == ".gif"
    records = wandb_records(run)
    logged = wandb_summary(records)
    assert logged["test/heading_error_deg"] == pytest.approx(summary["heading_error_deg"])
    assert logged["test/fragments"] == summary["fragments"]
    assert logged["test/stage"] == "oracle" and "train/loss" in logged
    (artifact,) = [r.artifact for r in records if r.WhichOneof("record_type") == "artifact"]
    assert artifact.type == "model" and [c.path for c in artifact.manifest.contents] == ["last.pt"]


@pytest.mark.slow
def test_a_csv_training_run_holds_its_figures_gif_and_test_metrics_in_its_logs(tmp_path):
    out, summary = _tiny_run(tmp_path, "csv")
    logs = out / "logs"
    assert sorted(p.name for p in (logs / "media").iterdir()) == \
        ["test_flight.gif", "test_flight.png", "training_curves.png"]
    assert json.loads((logs / "summary.json").read_text()) == summary
    with Image.open(logs / "media" / "test_flight.gif") as gif:
        assert gif.n_frames == 11  # eval.final_duration=2: 21 states, one frame per 2
    assert not (out / "wandb").exists()

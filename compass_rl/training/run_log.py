"""What a finished training run hands its logger: the figures, the test metrics, and (wandb,
``logger.checkpoint_artifact``) the final checkpoint.

* wandb: the images (``wandb.Image``) and the flight's GIF (``wandb.Video``) under
  ``final/<name>`` (``final/training_curves``, ``final/test_flight``,
  ``final/test_flight_animation``), the test metrics in the run's summary under
  ``test/<metric>`` (nested ones as ``test/by_class/<class>/<metric>``), the checkpoint as a
  ``model`` artifact.
* csv: the same files copied into ``<out_dir>/logs/media/`` and the test metrics in
  ``<out_dir>/logs/summary.json``, beside torchrl's ``logs/scalars/``.
"""

from __future__ import annotations

import dataclasses
import os
import shutil
import tempfile
from pathlib import Path

from compass_rl.config import command_for
from compass_rl.evaluation.flight import fly_and_score
from compass_rl.io import write_json_atomic
from compass_rl.log import get_logger
from compass_rl.evaluation.metrics import Trajectory
from compass_rl.evaluation.plots import flight_animation, headline_figure, save_figure

log = get_logger(__name__)

#: The test flight's figure and GIF in the run folder.
FLIGHT_FIGURE, FLIGHT_GIF = "test_flight.png", "test_flight.gif"


def draw_test_flight(policy, prompt, env_config, *, duration: float, settle_window: float,
                     out_dir: Path, title: str, progress: bool = False) -> dict[str, Path]:
    """Fly ``prompt`` (the first test prompt) alone from the test flights' first initial
    conditions and draw it: ``test_flight.png`` (the headline figure) and
    ``test_flight.gif`` in ``out_dir``. Returns ``{"test_flight": png,
    "test_flight_animation": gif}``."""
    config = dataclasses.replace(env_config, batch_size=1)
    rollout, _ = fly_and_score(policy, env_config=config, schedule=[command_for(prompt)],
                               duration=duration, settle_window=settle_window,
                               progress=progress)
    traj = Trajectory.from_rollout(rollout, dt=config.dt)
    figure = save_figure(headline_figure(traj, r_c=config.r_c, title=title),
                         out_dir / FLIGHT_FIGURE)
    gif = flight_animation(traj, out_dir / FLIGHT_GIF, r_c=config.r_c, title=title,
                           progress=progress)
    return {"test_flight": figure, "test_flight_animation": gif}


def flat_metrics(tree: dict, prefix: str) -> dict:
    """``{"by_class": {"plain": {"fragments": 1}}}`` as ``{"<prefix>/by_class/plain/fragments":
    1}``: numbers, text, flags, None and lists of them (intervals)."""
    out = {}
    for key, value in tree.items():
        if isinstance(value, dict):
            out |= flat_metrics(value, f"{prefix}/{key}")
        elif value is None or isinstance(value, (bool, int, float, str, list, tuple)):
            out[f"{prefix}/{key}"] = list(value) if isinstance(value, tuple) else value
    return out


def log_run_end(logger, *, media: dict[str, Path], metrics: dict,
                checkpoint: Path | None = None) -> None:
    """Hand a finished run's ``media`` (``{name: PNG or GIF file}``), its test ``metrics``
    and, for wandb, its ``checkpoint`` to ``logger`` (torchrl's CSVLogger or WandbLogger;
    None: nothing)."""
    kind = type(logger).__name__
    if kind == "WandbLogger":
        _to_wandb(logger.experiment, media=media, metrics=metrics, checkpoint=checkpoint)
    elif kind == "CSVLogger":
        _to_folder(Path(logger.experiment.log_dir), media=media, metrics=metrics)
        if checkpoint is not None:
            log.info("logger.checkpoint_artifact: only the wandb logger stores the checkpoint")


def _to_wandb(run, *, media: dict[str, Path], metrics: dict, checkpoint: Path | None) -> None:
    import wandb

    entries = {f"final/{name}": (wandb.Video(str(path), format="gif") if path.suffix == ".gif"
                                 else wandb.Image(str(path)))
               for name, path in media.items()}
    if entries:
        run.log(entries)
    run.summary.update(flat_metrics(metrics, "test"))
    if checkpoint is not None:  # its metadata: the headline metrics (wandb takes 100 keys)
        headline = {k: v for k, v in metrics.items() if not isinstance(v, dict)}
        artifact = wandb.Artifact(f"model-{run.id}", type="model", metadata=headline)
        artifact.add_file(str(checkpoint), name=checkpoint.name)
        run.log_artifact(artifact)


def _to_folder(folder: Path, *, media: dict[str, Path], metrics: dict) -> None:
    target = folder / "media"
    target.mkdir(parents=True, exist_ok=True)
    for path in media.values():
        fd, tmp = tempfile.mkstemp(dir=target, prefix=f".{path.name}.", suffix=".tmp")
        os.close(fd)
        try:
            shutil.copyfile(path, tmp)
            os.replace(tmp, target / path.name)
        finally:
            Path(tmp).unlink(missing_ok=True)
    write_json_atomic(folder / "summary.json", metrics)


def close_logger(logger) -> None:
    """End the logger's run (wandb: ``finish``, which flushes it; others: nothing)."""
    if type(logger).__name__ == "WandbLogger":
        logger.experiment.finish()

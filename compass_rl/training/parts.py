"""The training recipe's parts, built from its resolved config (``recipes/dagger_bc.py``).

Each ``make_*`` takes the run config and returns one part: the envs, the policy (engine,
programs, backbone, reader, ψ), its warm start, the replay buffers, the collectors, the
trainer and the scalar log. A script composes the same parts in the same order.
"""

from __future__ import annotations

import functools
import os
from pathlib import Path

import torch
from omegaconf import DictConfig, OmegaConf

from compass_rl.checkpoint import TrainingState, flat_config, load_checkpoint
from compass_rl.config import EnvConfig
from compass_rl.training.dagger import DAggerCollector, MultiProcessDAggerCollector, make_buffer
from compass_rl.distributed import rank_seed, wrap_ddp
from compass_rl.envs import make_env
from compass_rl.envs.builders import make_schedule
from compass_rl.envs.dynamics import OBS_DIM
from compass_rl.training.fold import fold_reader_from, fold_widths, folds_reader
from compass_rl.log import get_logger
from compass_rl.evaluation.plots import read_scalars, save_figure, training_curves
from compass_rl.modules.policy import CompassPolicy
from compass_rl.training.run_log import close_logger, log_run_end
from compass_rl.policies import make_policy
from compass_rl.training.runs import plan_resumed_schedule
from compass_rl.training.tbptt import TBPTTTrainer
from compass_rl.training.aids import (calibrate_reasoner, init_weights_from, pretrain_reader,
                                 reader_fit_summary, reader_fit_warning)

log = get_logger(__name__)


def source_config(cfg: DictConfig) -> dict | None:
    """The run config of ``init_from``'s checkpoint (None: no ``init_from``)."""
    return load_checkpoint(cfg.init_from, expect=("config",))["config"] if cfg.init_from else None


def input_mlp_widths(cfg: DictConfig) -> list[int]:
    """``backbone.encoder_hidden`` of a run that starts from ``init_from``: the checkpoint's
    own, or the widths that hold the folded reader (:func:`~compass_rl.training.fold.folds_reader`)."""
    source = source_config(cfg)
    if folds_reader(cfg.stage, cfg.model.context, source):
        return list(fold_widths(reader_hidden=cfg.model.reader.hidden, obs_dim=OBS_DIM,
                                hidden=cfg.backbone.hidden))
    return list(source["backbone"].get("encoder_hidden", []))


def make_team_envs(cfg: DictConfig, device) -> dict:
    """One batched env per team size (``env.team_sizes``), ``env.fleets`` fleets each."""
    e = cfg.env
    return {n: make_env(config=EnvConfig(n_agents=n, batch_size=e.fleets, seed=cfg.seed,
                                         device=device, dt=e.dt, a_max=e.a_max, r_c=e.r_c,
                                         density=e.density, init_speed=e.init_speed),
                        schedule=make_schedule(command="go east"))
            for n in e.team_sizes}


def make_training_policy(cfg: DictConfig, *, obs_dim: int, prompts: list,
                         progress: bool = False) -> CompassPolicy:
    """The run's policy (:func:`~compass_rl.policies.make_policy`); past the oracle stage with
    its engine and the programs of every prompt it trains, validates or tests on."""
    return make_policy(OmegaConf.to_container(cfg), obs_dim=obs_dim, prompts=prompts,
                       prefix_dir=cfg.traces.get("prefix_dir"), progress=progress)


def frozen_backbone(cfg: DictConfig) -> bool:
    """Whether the run keeps its backbone as ``init_from`` left it (``train.backbone_lr=0``)."""
    return cfg.train.backbone_lr == 0


def warm_start(policy: CompassPolicy, cfg: DictConfig, *, train_prompts: list,
               resumed: bool = False, progress: bool = False) -> None:
    """Start a new run from ``init_from``: take its weights and fold its reader
    (:func:`~compass_rl.training.fold.folds_reader`); a fresh reasoner is calibrated and its reader
    pretrained (a taken one keeps the statistics its reader was fitted on). A resumed run
    only freezes its backbone (``train.backbone_lr=0``) again: its weights come from its
    checkpoint. ``loss.replay_z`` keeps g (and the other goal tokens) at their start."""
    if cfg.loss.replay_z:  # the stored z were read with this g: it stays
        policy.reasoner.requires_grad_(False)
    if resumed:
        if frozen_backbone(cfg):
            policy.backbone.requires_grad_(False)
        return
    skipped, fingerprint, source = [], None, source_config(cfg)
    if cfg.init_from:
        skipped = init_weights_from(policy, cfg.init_from)
        fingerprint = load_checkpoint(cfg.init_from, expect=("fingerprint",))["fingerprint"]
        log.info(f"initialised from {cfg.init_from}; not taken: {skipped}")
    if folds_reader(cfg.stage, cfg.model.context, source):  # the paper's wiring from the reader
        losses = fold_reader_from(policy, cfg.init_from, train_prompts,
                                  steps=cfg.pretrain.fold_steps, seed=cfg.seed)
        log.info(f"reader folded into the input MLP: distillation loss {losses[0]:.4f} -> "
                 f"{losses[-1]:.4f}")
    if frozen_backbone(cfg):  # only g, the reader (and psi) learn; BC still flows through
        # an oracle backbone takes the command: z can enter it only through the reader
        if fingerprint is not None and (fingerprint["context"] or "command") != cfg.model.context:
            raise SystemExit(f"train.backbone_lr=0 needs a backbone trained for "
                             f"model.context={cfg.model.context}, and {cfg.init_from} does not "
                             "hold one: use model.context=command or a backbone_lr above 0")
        policy.backbone.requires_grad_(False)
    if cfg.stage == "loop" and fingerprint is not None and fingerprint["stage"] == "language":
        policy.feedback.start_silent()  # continue the language stage exactly: f = 0 at first
    if cfg.stage != "oracle" and (not cfg.init_from or "reasoner.z_mean" in skipped):
        calibrate_reasoner(policy, train_prompts, progress=progress)
        losses = pretrain_reader(policy, train_prompts, steps=cfg.pretrain.steps,
                                 lr=cfg.pretrain.lr, weight_decay=cfg.train.weight_decay,
                                 seed=cfg.seed, kl_weight=cfg.loss.reader_kl_weight,
                                 progress=progress)
        if losses:
            log.info(f"reader pretrained: {reader_fit_summary(losses)}")
            warning = reader_fit_warning(losses)
            if warning:
                log.warning(warning)


def slice_shape(cfg: DictConfig) -> tuple[int, int]:
    """``(fleet-steps per slice, slices per batch)``: the oracle has no recurrence, so it
    draws as many fleet-steps, each alone."""
    steps = cfg.buffer.slice_reasoning_steps * cfg.env.reason_every
    if cfg.stage == "oracle":
        return 1, cfg.buffer.batch_slices * steps
    return steps, cfg.buffer.batch_slices


def make_buffers(cfg: DictConfig, envs: dict, scratch: Path) -> dict:
    """One memory-mapped replay buffer per team size under ``scratch`` (rebuilt by every
    run; checkpoints hold the durable copy)."""
    slice_steps, batch_slices = slice_shape(cfg)
    return {n: make_buffer(capacity=cfg.buffer.capacity, slice_steps=slice_steps,
                           batch_slices=batch_slices, scratch_dir=scratch / f"N{n}")
            for n in envs}


def make_collectors(cfg: DictConfig, *, envs: dict, policy, expert, buffers: dict, prompts,
                    rank: int = 0, epoch0: int = 0) -> dict:
    """One DAgger collector per team size: in this process (``collector.workers=0``) or in
    torchrl MultiSyncCollector workers, whose seeds move on with the rank and the epoch."""
    steps = int(round(cfg.env.episode_seconds / cfg.env.dt))
    common = dict(learner=policy, expert=expert, prompts=prompts,
                  episode_steps=steps, store_feedback=cfg.stage == "loop",
                  store_z=cfg.loss.replay_z)
    if cfg.collector.workers == 0:
        return {n: DAggerCollector(env=envs[n], buffer=buffers[n], **common) for n in envs}
    return {n: MultiProcessDAggerCollector(
        config=envs[n].config, workers=cfg.collector.workers, buffer=buffers[n],
        seed=rank_seed(cfg.seed, rank) + 10_007 * epoch0 + 101 * n, **common) for n in envs}


def make_trainer(cfg: DictConfig, policy: CompassPolicy, *, distributed=None) -> TBPTTTrainer:
    """AdamW over the learnable weights (ψ at its own ``train.feedback_lr``: the LM is very
    sensitive to f; the backbone at ``train.backbone_lr`` and g with its learned tokens and
    layer vectors at ``train.goal_lr`` when set), a cosine schedule over the run's updates,
    and the TBPTT loss."""
    own = []  # (parameters, learning rate) of each part apart from train.lr
    if policy.feedback is not None:
        own.append((list(policy.feedback.parameters()), cfg.train.feedback_lr))
    if cfg.train.backbone_lr is not None:
        own.append((list(policy.backbone.parameters()), cfg.train.backbone_lr))
    if cfg.train.goal_lr is not None and policy.reasoner is not None:
        own.append((list(policy.reasoner.parameters()), cfg.train.goal_lr))
    apart = {id(q) for params, _ in own for q in params}
    groups = [{"params": [q for q in policy.parameters() if q.requires_grad and id(q) not in apart]}]
    groups += [{"params": [q for q in params if q.requires_grad], "lr": lr}
               for params, lr in own if any(q.requires_grad for q in params)]
    optimizer = torch.optim.AdamW(groups, lr=cfg.train.lr, weight_decay=cfg.train.weight_decay)
    total = cfg.train.epochs * cfg.train.updates_per_epoch
    scheduler = torch.optim.lr_scheduler.CosineAnnealingLR(optimizer, T_max=max(1, total))
    wrap = (functools.partial(wrap_ddp, info=distributed)
            if distributed is not None and distributed.distributed else None)
    return TBPTTTrainer(policy=policy, optimizer=optimizer, scheduler=scheduler,
                        slice_steps=slice_shape(cfg)[0], a_max=cfg.env.a_max,
                        grad_clip=cfg.train.grad_clip,
                        aux_weight=0.0 if cfg.stage == "oracle" else cfg.loss.aux_weight,
                        replay_z=cfg.loss.replay_z,
                        reader_kl_weight=cfg.loss.reader_kl_weight, wrap=wrap)


def make_logger(backend: str, *, out_dir: Path, project: str, run_id: str | None = None):
    """torchrl's CSV or wandb logger (wandb offline unless configured), or None.

    ``run_id``: the wandb run to continue (a resumed run's, from its checkpoint); None starts
    a new one. :func:`logger_run_id` gives the id to store."""
    if backend in ("none", "", None):
        return None
    if backend == "csv":
        from torchrl.record.loggers.csv import CSVLogger

        return CSVLogger(exp_name="logs", log_dir=str(out_dir))
    if backend == "wandb":
        from torchrl.record.loggers.wandb import WandbLogger

        return WandbLogger(exp_name=out_dir.name, save_dir=str(out_dir), project=project,
                           offline=os.environ.get("WANDB_MODE", "offline") == "offline",
                           id=run_id, resume="allow" if run_id else None)
    raise ValueError(f"logger.backend={backend!r} is unknown: choose csv, wandb or none")


def logger_run_id(logger) -> str | None:
    """The wandb run id of ``logger`` (kept in every checkpoint; None for other loggers)."""
    experiment = getattr(logger, "experiment", None)
    return getattr(experiment, "id", None) if type(logger).__name__ == "WandbLogger" else None


def make_scalar_log(cfg: DictConfig, out_dir: Path, *, resumed: dict | None,
                    main: bool = True) -> "ScalarLog":
    """The run's :class:`ScalarLog` over ``logger.backend`` (rank 0 only): a new run logs its
    resolved config as hyperparameters; a resumed one continues its wandb run."""
    logger = (make_logger(cfg.logger.backend, out_dir=out_dir, project=cfg.logger.project,
                          run_id=(resumed or {}).get("wandb_run_id")) if main else None)
    if logger is not None and resumed is None:
        logger.log_hparams(flat_config(OmegaConf.to_container(cfg, resolve=True)))
    return ScalarLog(logger)


def resume_training(state: TrainingState, resumed: dict, cfg: DictConfig) -> int:
    """Restore ``state`` from the checkpoint ``resumed``, re-plan the cosine schedule when
    ``train.epochs`` changed; the epochs already trained."""
    done = state.restore(resumed)
    if cfg.train.epochs != resumed["config"]["train"]["epochs"]:
        plan_resumed_schedule(state.trainer.optimizer, state.trainer.scheduler,
                              total=max(1, cfg.train.epochs * cfg.train.updates_per_epoch),
                              done=done * cfg.train.updates_per_epoch)
    log.info(f"resumed {state.checkpoints.folder.parent} at epoch {done}")
    return done


def shutdown_collectors(collectors: dict) -> None:
    """Stop the worker processes of multi-process collectors (in-process ones hold none)."""
    for c in collectors.values():
        if isinstance(c, MultiProcessDAggerCollector):
            c.shutdown()


class ScalarLog:
    """A run's scalars: to its torchrl logger (None: none), and kept for the curves figure.
    At the end it hands the logger the run's figures and test metrics
    (:meth:`log_final`) and ends the logger's run (:meth:`close`)."""

    def __init__(self, logger):
        self.logger, self.history = logger, {}

    def __call__(self, metrics: dict, step: int) -> None:
        for k, v in metrics.items():
            self.history.setdefault(k, []).append((step, float(v)))
            if self.logger is not None:
                self.logger.log_scalar(k, float(v), step=step)

    def save_curves(self, out_dir: Path, *, title: str) -> Path:
        """``training_curves.png``: from the CSV log, which spans every resume of the run,
        or from this process's scalars."""
        scalars = out_dir / "logs" / "scalars"
        path = out_dir / "training_curves.png"
        save_figure(training_curves(read_scalars(scalars) if scalars.is_dir() else self.history,
                                    title=title), path)
        return path

    def log_final(self, *, media: dict[str, Path], metrics: dict,
                  checkpoint: Path | None = None) -> None:
        """Hand the logger the run's figures and GIF (``media``: ``{name: file}``), its test
        ``metrics`` and (wandb) its final ``checkpoint`` as a model artifact
        (:mod:`compass_rl.training.run_log`)."""
        log_run_end(self.logger, media=media, metrics=metrics, checkpoint=checkpoint)

    def close(self) -> None:
        """End the logger's run (wandb: ``finish``)."""
        close_logger(self.logger)

"""Train COMPASS: behaviour cloning with DAgger relabelling and truncated BPTT.

    python recipes/dagger_bc.py                          # the curriculum: the released policy
    python recipes/dagger_bc.py engine=smollm2 out_dir=outputs/train/smollm2   # swap a part
    python recipes/dagger_bc.py preset=reader init_from=<oracle run>/checkpoints/last.pt
    python recipes/dagger_bc.py stage=oracle engine=tiny  # one run on the base settings
    python recipes/dagger_bc.py ... resume=true          # continue a killed run

``stage=curriculum`` (the default) runs the stage presets of ``curriculum`` in order, each
into ``out_dir/<stage>`` (compass_rl.training.curriculum), and writes the last stage's release into
``out_dir/release`` (compass_rl.release). Stdout is one JSON line, the final test metrics;
logs and progress go to stderr.
"""

if __name__ == "__main__":  # --help and misspelt keys are answered before torch is imported
    from compass_rl.cli import preflight

    preflight(__file__, "config", "dagger_bc")

import shutil
import sys
import time
from pathlib import Path

import hydra
import torch
from hydra import compose
from hydra.core.hydra_config import HydraConfig
from omegaconf import DictConfig, OmegaConf
from tqdm.auto import tqdm

from compass_rl.training.parts import (ScalarLog, input_mlp_widths, logger_run_id, make_buffers,
                                 make_collectors, make_scalar_log, make_team_envs, make_trainer,
                                 make_training_policy, resume_training, shutdown_collectors,
                                 warm_start)
from compass_rl.checkpoint import RunCheckpoints, TrainingState
from compass_rl.cli import emit_result, run_folder
from compass_rl.config import dataclass_from_mapping
from compass_rl.training.curriculum import (check_curriculum, run_curriculum, stage_args,
                                            stage_overrides)
from compass_rl.training.dagger import BetaConfig, BetaSchedule
from compass_rl.distributed import (barrier, init_distributed, rank_seed, report_replicas,
                                    shutdown)
from compass_rl.language.engines import resolve_device
from compass_rl.errors import one_line_errors
from compass_rl.expert import expert_config_from
from compass_rl.evaluation.flight import make_expert
from compass_rl.inputs import rounded
from compass_rl.io import write_json_atomic
from compass_rl.keys import OBSERVATION
from compass_rl.log import get_logger
from compass_rl.modules.policy import STAGES
from compass_rl.precision import dtype_name, keep_freed_memory, peak_rss_gb
from compass_rl.release import export_release
from compass_rl.training.profile import PhaseClock
from compass_rl.training.run_log import draw_test_flight
from compass_rl.training.runs import check_run_config, claim_run_folder, open_run, run_fingerprint
from compass_rl.evaluation.evaluate import evaluate, held_out_flights
from compass_rl.training.aids import balance_classes, run_prompts

log = get_logger("compass_rl.dagger_bc")


@hydra.main(version_base="1.3", config_path="config", config_name="dagger_bc")
@one_line_errors
def main(cfg: DictConfig) -> None:
    keep_freed_memory()
    # config (interpolations such as backbone.r_c = ${env.r_c} resolved once, here)
    OmegaConf.resolve(cfg)
    if cfg.stage == "curriculum":
        return train_curriculum(cfg)
    clock = PhaseClock()  # where the run's time goes: phases_s in its summary
    check_run_config(cfg, stages=STAGES)
    dist = init_distributed()  # rank 0 of 1 without torchrun
    if not dist.is_main:  # one rank speaks
        get_logger("compass_rl").setLevel("WARNING")
    progress = cfg.progress and dist.is_main
    torch.manual_seed(cfg.seed)  # the same initial weights on every rank
    out_dir = run_folder(cfg.out_dir)  # -m: each job in out_dir/<job number>
    cfg.out_dir = str(out_dir)
    if cfg.init_from and not cfg.backbone.encoder_hidden:
        cfg.backbone.encoder_hidden = input_mlp_widths(cfg)
    train_prompts, val_prompts = run_prompts(cfg)
    # the env flies on the LM's device (the oracle stage has no LM)
    device = "cpu" if cfg.stage == "oracle" else resolve_device(cfg.engine.device)
    test_prompts, eval_config = held_out_flights(cfg, device)  # also the validation flights' env
    fingerprint = run_fingerprint(cfg, world_size=dist.world_size)
    checkpoints = RunCheckpoints(out_dir / "checkpoints", rank_dir=f"rank{dist.rank}")
    resumed = open_run(cfg, checkpoints, fingerprint=fingerprint)
    if dist.is_main:
        claim_run_folder(out_dir, cfg, resumed=resumed is not None)

    # env
    envs = make_team_envs(cfg, device)
    obs_dim = next(iter(envs.values())).observation_spec[OBSERVATION].shape[-1]

    # modules
    policy = make_training_policy(cfg, obs_dim=obs_dim, progress=progress,
                                  prompts=train_prompts + val_prompts + test_prompts)
    clock.lap("setup")  # config checks, folder, envs, the policy with its engine and cache
    with clock("warm start"):
        warm_start(policy, cfg, train_prompts=train_prompts, resumed=resumed is not None,
                   progress=progress)
    expert = make_expert(config=expert_config_from(OmegaConf.to_container(cfg.expert)),
                         env_config=envs[cfg.env.team_sizes[0]].config, relabel=True)

    # collector and buffer, one per team size and rank (the scratch memmaps are rebuilt;
    # checkpoints hold the durable copy)
    scratch = out_dir / "buffer" / f"rank{dist.rank}"
    shutil.rmtree(scratch, ignore_errors=True)
    buffers = make_buffers(cfg, envs, scratch)
    collectors = make_collectors(cfg, envs=envs, policy=policy, expert=expert, buffers=buffers,
                                 prompts=balance_classes(train_prompts), rank=dist.rank,
                                 epoch0=resumed["epoch"] if resumed is not None else 0)

    # loss and optimiser
    trainer = make_trainer(cfg, policy, distributed=dist)
    beta = BetaSchedule(dataclass_from_mapping(BetaConfig, OmegaConf.to_container(cfg.dagger)))
    gen = torch.Generator().manual_seed(rank_seed(cfg.seed, dist.rank))  # each rank its data
    state = TrainingState(checkpoints=checkpoints, policy=policy, trainer=trainer, beta=beta,
                          generator=gen, collectors=collectors, buffers=buffers,
                          distributed=dist)
    start_epoch = 0 if resumed is None else resume_training(state, resumed, cfg)
    scalars = make_scalar_log(cfg, out_dir, resumed=resumed, main=dist.is_main)

    # training loop
    record = dict(fingerprint=fingerprint, config=OmegaConf.to_container(cfg, resolve=True),
                  wandb_run_id=logger_run_id(scalars.logger))
    train_epochs(cfg, state, scalars=scalars, start_epoch=start_epoch, record=record,
                 validation=(val_prompts, eval_config), clock=clock, progress=progress)

    # evaluation on test prompts of the trained classes (rank 0; the weights are the same)
    shutdown_collectors(collectors)
    if dist.is_main:
        with clock("figures"):
            media = {"training_curves": scalars.save_curves(
                out_dir, title=f"{out_dir.name}: {cfg.stage}, {cfg.backbone.name}")}
            if cfg.logger.test_flight and test_prompts and cfg.eval.final_duration > 0:
                # the first test prompt, flown alone
                media |= draw_test_flight(
                    policy, test_prompts[0], eval_config, duration=cfg.eval.final_duration,
                    settle_window=cfg.eval.settle_window, out_dir=out_dir, progress=progress,
                    title=f"{cfg.stage}, {cfg.backbone.name}: \"{test_prompts[0].text}\", "
                          f"N = {eval_config.n_agents}")
        summary = final_evaluation(cfg, policy, test_prompts, eval_config, out_dir=out_dir,
                                   clock=clock, progress=progress)
        scalars.log_final(media=media, metrics=summary,
                          checkpoint=checkpoints.last if cfg.logger.checkpoint_artifact else None)

    # shutdown
    for env in envs.values():
        env.close()
    report_replicas(dist, policy)  # DDP keeps the replicas equal: each rank says what it holds
    barrier(dist)
    shutdown(dist)
    scalars.close()
    if dist.is_main:
        log.info(f"wrote {checkpoints.last} and {out_dir / 'metrics.json'}")
        emit_result(summary)


def train_curriculum(cfg: DictConfig) -> None:
    """Every stage of ``cfg.curriculum``, each in its own process, then the release of the
    last one (its weights, manifest and test flights) into ``out_dir/release``."""
    script = Path(__file__).resolve()
    stages = check_curriculum(cfg.curriculum, script.parent / "config" / "preset")
    hydra_cfg = HydraConfig.get()
    out_dir = Path(cfg.out_dir)
    overrides = stage_overrides(list(hydra_cfg.overrides.task))
    for k, name in enumerate(stages):  # refuse a bad setting before the first stage trains
        start = cfg.init_from if k == 0 else str(out_dir / stages[k - 1] / "checkpoints/last.pt")
        stage_cfg = compose(config_name=hydra_cfg.job.config_name,
                            overrides=stage_args(name, overrides=overrides,
                                                 folder=out_dir / name, init_from=start,
                                                 prefix_dir=out_dir / "prefix",
                                                 last=k == len(stages) - 1))
        OmegaConf.resolve(stage_cfg)
        check_run_config(stage_cfg, stages=STAGES)
    summaries = run_curriculum(script=str(script), out_dir=out_dir, stages=stages,
                               overrides=overrides, init_from=cfg.init_from,
                               config_name=hydra_cfg.job.config_name)
    manifest = export_release(out_dir / stages[-1], out_dir / "release",
                              command=["recipes/dagger_bc.py", *sys.argv[1:]], stages=summaries,
                              code=script.parents[1])
    log.info(f"wrote {out_dir / 'release'} (stages: {', '.join(stages)}; "
             f"{manifest['wall_s']['total']} s)")
    emit_result(manifest["metrics"])


def train_epochs(cfg: DictConfig, state: TrainingState, *, scalars: ScalarLog,
                 start_epoch: int, record: dict, validation: tuple, clock: PhaseClock,
                 progress: bool) -> None:
    """Epochs ``start_epoch`` .. ``train.epochs``: collect with the DAgger mixture, update,
    log, validate (lowering beta), checkpoint; each phase timed on ``clock``."""
    policy, trainer, beta, gen = state.policy, state.trainer, state.beta, state.generator
    buffers, collectors = state.buffers, state.collectors
    val_prompts, eval_config = validation
    bar = tqdm(range(start_epoch, cfg.train.epochs), desc=f"train ({cfg.stage})", unit="epoch",
               disable=not progress, initial=start_epoch, total=cfg.train.epochs)
    for epoch in bar:
        t0 = time.perf_counter()
        with clock("collect"):
            collected = [c.collect(beta=beta.beta, generator=gen, progress=progress)
                         for c in collectors.values()]
        t_collect = time.perf_counter() - t0
        sizes = list(buffers)
        with clock("update"):
            losses = [trainer.step(buffers[sizes[u % len(sizes)]].sample())
                      for u in range(cfg.train.updates_per_epoch)]
        step = (epoch + 1) * cfg.train.updates_per_epoch
        scalars(epoch_scalars(losses, collected, beta=beta.beta, t_collect=t_collect,
                              t_update=time.perf_counter() - t0 - t_collect), step)
        loss = scalars.history["train/loss"][-1][1]
        bar.set_postfix(loss=f"{loss:.3f}", beta=f"{beta.beta:.2f}")
        if (epoch + 1) % cfg.eval.every == 0:
            with clock("validate"):
                val = evaluate(policy, val_prompts, env_config=eval_config,
                               duration=cfg.eval.duration, settle_window=cfg.eval.settle_window,
                               progress=progress)["summary"]
            lowered = beta.update(val)  # every rank flies the same validation: beta in step
            scalars({f"eval/{k}": v for k, v in val.items() if isinstance(v, (int, float))}
                    | {"eval/beta_lowered": float(lowered)}, step)
            log.info(f"epoch {epoch + 1}: loss {loss:.3f}, val heading error "
                     f"{rounded(val['heading_error_deg'], 3)}, fragments {val['fragments']}, "
                     f"beta {beta.beta:.2f}")
        if (epoch + 1) % cfg.checkpoint.every == 0 or epoch + 1 == cfg.train.epochs:
            state.save(epoch + 1, **record)


def final_evaluation(cfg: DictConfig, policy, test_prompts: list, eval_config, *, out_dir: Path,
                     clock: PhaseClock, progress: bool) -> dict:
    """Fly the test prompts; write ``metrics.json`` (summary, with the run's wall time and
    its phases, and per flight); the summary. ``eval.final_duration=0`` flies none: the
    summary then holds the run's wall time and phases with ``flights`` 0."""
    final = {"summary": {"flights": 0}, "per_flight": []}
    if cfg.eval.final_duration > 0:
        with clock("test flights"):
            final = evaluate(policy, test_prompts, env_config=eval_config,
                             duration=cfg.eval.final_duration,
                             settle_window=cfg.eval.settle_window, progress=progress)
    summary = {"stage": cfg.stage, "backbone": cfg.backbone.name,
               "engine": None if cfg.stage == "oracle" else cfg.engine.name,
               **final["summary"], "wall_s": clock.elapsed(), "phases_s": clock.phases(), "peak_rss_gb": peak_rss_gb(),
               "engine_dtype": policy.reasoner and dtype_name(policy.reasoner.engine.dtype),
               "compute_dtype": dtype_name(policy.backbone.compute_dtype)}
    write_json_atomic(out_dir / "metrics.json", {"summary": summary,
                                                 "per_flight": final["per_flight"]})
    return summary


def epoch_scalars(losses: list[dict], collected: list[dict], *, beta: float, t_collect: float,
                  t_update: float) -> dict:
    """An epoch's training scalars: mean loss (and auxiliary loss), beta, the learning rate,
    the learner's share of the executed actions, and the time spent collecting and updating."""
    aux = [m["loss_aux"] for m in losses if m["loss_aux"] is not None]
    return ({"train/loss": sum(m["loss"] for m in losses) / len(losses), "train/beta": beta,
             "train/lr": losses[-1]["lr"],
             "train/learner_share": sum(c["learner_share"] for c in collected) / len(collected),
             "time/collect_s": t_collect, "time/update_s": t_update}
            | ({"train/loss_aux": sum(aux) / len(aux)} if aux else {}))


if __name__ == "__main__":
    main()

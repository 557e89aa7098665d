"""Train COMPASS: behaviour cloning with DAgger relabelling and truncated BPTT.

    python recipes/dagger_bc.py stage=oracle engine=tiny
    python recipes/dagger_bc.py stage=language engine=smollm2 policy=mast
    python recipes/dagger_bc.py stage=loop init_from=outputs/train/language-mast-smollm2/checkpoints/last.pt
    python recipes/dagger_bc.py ... resume=true          # continue a killed run

The last line of output is one JSON object with the final test metrics.
"""

import functools
import json
import shutil
import sys
import time
from pathlib import Path

import hydra
import torch
from hydra.core.hydra_config import HydraConfig
from omegaconf import DictConfig, OmegaConf
from tqdm.auto import tqdm

from compass_rl.checkpoint import (RunCheckpoints, load_buffer, load_checkpoint, rng_state,
                                   save_buffer, save_checkpoint, set_rng_state)
from compass_rl.config import EnvConfig, dataclass_from_mapping
from compass_rl.expert import expert_config_from
from compass_rl.corpus import build_corpus
from compass_rl.dagger import (BetaConfig, BetaSchedule, DAggerCollector,
                               MultiProcessDAggerCollector, make_buffer)
from compass_rl.distributed import barrier, init_distributed, shutdown, wrap_ddp
from compass_rl.engines import EngineConfig, make_engine, resolve_device
from compass_rl.envs import make_env
from compass_rl.envs.builders import make_schedule
from compass_rl.flight import make_expert
from compass_rl.envs.dynamics import OBS_DIM
from compass_rl.errors import one_line_errors
from compass_rl.fold import fold_reader_from, fold_widths
from compass_rl.io import write_json_atomic
from compass_rl.runs import (check_counts, check_resumed_epochs, claim_run_folder, flat_config,
                             plan_resumed_schedule, resume_changes)
from compass_rl.keys import OBSERVATION
from compass_rl.plots import read_scalars, save_figure, training_curves
from compass_rl.policy import STAGES
from compass_rl.precision import dtype_name, keep_freed_memory, peak_rss_gb
from compass_rl.tbptt import TBPTTTrainer
from compass_rl.traces import SamplingConfig, TraceStore
from compass_rl.training import (balance_classes, build_policy, calibrate_reasoner, draw_prompts,
                                 evaluate, held_out_flights, init_weights_from, load_programs,
                                 logger_run_id, make_logger, pretrain_reader)


@hydra.main(version_base="1.3", config_path="config", config_name="dagger_bc")
@one_line_errors
def main(cfg: DictConfig) -> None:
    keep_freed_memory()
    # config (interpolations such as policy.r_c = ${env.r_c} resolved once, here)
    OmegaConf.resolve(cfg)
    t_start = time.time()
    check_counts(cfg)
    if cfg.stage not in STAGES:
        raise SystemExit(f"stage={cfg.stage!r} is unknown: choose one of {STAGES}")
    if cfg.collector.workers < 0:
        raise SystemExit(f"collector.workers={cfg.collector.workers} is invalid: use 0 (collect "
                         "in this process) or the number of collector processes")
    if cfg.train.freeze_backbone and (cfg.stage == "oracle" or not (cfg.init_from or cfg.resume)):
        raise SystemExit("train.freeze_backbone=true keeps a trained backbone: use it with "
                         "stage=language or loop and init_from=<an earlier stage's checkpoint>")
    dist = init_distributed(cfg.distributed.backend)  # rank 0 of 1 without torchrun
    main_rank = dist.is_main
    progress = cfg.progress and main_rank
    torch.manual_seed(cfg.seed)  # the same initial weights on every rank
    out_dir = Path(HydraConfig.get().runtime.output_dir)  # out_dir, or out_dir/<job> under -m
    cfg.out_dir = str(out_dir)
    rank_dir = f"rank{dist.rank}"
    checkpoints = RunCheckpoints(out_dir / "checkpoints", rank_dir=rank_dir)
    ckpt_path = checkpoints.last
    if cfg.init_from and not cfg.policy.encoder_hidden:
        # the input MLP is the one of the checkpoint it starts from, or holds the folded reader
        source_policy = load_checkpoint(cfg.init_from, expect=("config",))["config"]["policy"]
        cfg.policy.encoder_hidden = (
            list(fold_widths(reader_hidden=cfg.train.reader_hidden, obs_dim=OBS_DIM,
                             student_hidden=cfg.train.fold_hidden, hidden=cfg.policy.hidden))
            if cfg.train.fold_reader else source_policy.get("encoder_hidden", []))
    policy_settings = {k: v for k, v in OmegaConf.to_container(cfg.policy).items() if k != "name"}
    env_keys = {"dt": cfg.env.dt, "a_max": cfg.env.a_max, "r_c": cfg.env.r_c,
                "density": cfg.env.density, "init_speed": cfg.env.init_speed}
    expert_config = expert_config_from(OmegaConf.to_container(cfg.expert))
    beta = BetaSchedule(dataclass_from_mapping(BetaConfig, OmegaConf.to_container(cfg.dagger)))
    corpus = build_corpus(cfg.data.corpus_seed)
    classes = list(cfg.data.classes)
    train_prompts = draw_prompts(corpus, classes=classes, split="train",
                                 per_class=cfg.data.prompts_per_class, seed=cfg.seed)
    val_prompts = draw_prompts(corpus, classes=classes, split="val",
                               per_class=cfg.data.val_prompts_per_class, seed=cfg.seed)
    # the env flies on the LM's device (the oracle stage has no LM)
    device = "cpu" if cfg.stage == "oracle" else resolve_device(cfg.engine.device)
    test_prompts, eval_config = held_out_flights(cfg, device)  # also the validation flights' env
    fingerprint = {"stage": cfg.stage, "policy": OmegaConf.to_container(cfg.policy),
                   "expert": OmegaConf.to_container(cfg.expert),
                   "classes": classes, "prompts_per_class": cfg.data.prompts_per_class,
                   "team_sizes": list(cfg.env.team_sizes), "reason_every": cfg.env.reason_every,
                   "engine": None if cfg.stage == "oracle" else OmegaConf.to_container(cfg.engine),
                   "traces": None if cfg.stage == "oracle" else OmegaConf.to_container(cfg.traces),
                   "context": None if cfg.stage == "oracle" else cfg.context,
                   "feedback_rest": None if cfg.stage == "oracle" else cfg.train.feedback_rest,
                   "freeze_backbone": cfg.train.freeze_backbone,
                   "compute_dtype": cfg.compute_dtype, "world_size": dist.world_size}
    resumed = None
    if cfg.resume and not checkpoints.exists():  # killed before its first checkpoint
        print(f"no checkpoint in {out_dir} yet: starting the run", file=sys.stderr)
    elif cfg.resume:
        resumed = checkpoints.resume(fingerprint=fingerprint, team_sizes=cfg.env.team_sizes)
        check_resumed_epochs(done=resumed["epoch"], epochs=cfg.train.epochs)
        changed = resume_changes(resumed["config"], OmegaConf.to_container(cfg, resolve=True))
        if changed:
            raise SystemExit(f"resume=true with settings that differ from the run's: {changed}; "
                             "resume with the run's settings (train.epochs may change) or start "
                             "a new out_dir with init_from= (nothing was overwritten)")
    elif checkpoints.exists():
        raise SystemExit(f"{out_dir} already holds a run: pass resume=true to continue it or "
                         "choose another out_dir (nothing was overwritten)")
    if main_rank:
        claim_run_folder(out_dir, cfg, resumed=resumed is not None)
    steps = int(round(cfg.env.episode_seconds / cfg.env.dt))

    # env
    envs = {n: make_env(config=EnvConfig(n_agents=n, batch_size=cfg.env.fleets, seed=cfg.seed,
                                         device=device, **env_keys),
                        schedule=make_schedule(command="go east"))
            for n in cfg.env.team_sizes}
    obs_dim = next(iter(envs.values())).observation_spec[OBSERVATION].shape[-1]

    # modules
    engine = programs = rows = None
    if cfg.stage != "oracle":
        engine = make_engine(dataclass_from_mapping(EngineConfig, OmegaConf.to_container(cfg.engine)))
        store = TraceStore(cfg.traces.dir, engine=engine.identity)
        sampling = dataclass_from_mapping(SamplingConfig, OmegaConf.to_container(cfg.traces.sampling))
        programs, rows, trace_stats = load_programs(
            engine, store, train_prompts + val_prompts + test_prompts, k=cfg.traces.k,
            sampling=sampling, seed=cfg.traces.seed, rose=cfg.traces.rose, cue=cfg.traces.cue,
            progress=progress)
        if main_rank:
            print(f"traces: {json.dumps(trace_stats)}; {len(programs)} programs", file=sys.stderr)
    policy = build_policy(stage=cfg.stage, policy_name=cfg.policy.name,
                          policy_settings=policy_settings, obs_dim=obs_dim, engine=engine,
                          programs=programs, rows=rows, feedback_hidden=cfg.train.feedback_hidden,
                          context=cfg.context, reader_hidden=cfg.train.reader_hidden,
                          reader_anchors=cfg.train.reader_anchors,
                          reason_every=cfg.env.reason_every, dt=cfg.env.dt, seed=cfg.seed,
                          prompt_texts={p.index: p.text
                                        for p in train_prompts + val_prompts + test_prompts},
                          rose=cfg.traces.rose, cue=cfg.traces.cue,
                          feedback_rest=cfg.train.feedback_rest, compute_dtype=cfg.compute_dtype,
                          prefix_cache_gb=cfg.prefix_cache.budget_gb, progress=progress)
    if policy.reasoner is not None and main_rank:
        print(policy.reasoner.cache.plan.describe(), file=sys.stderr)
    skipped, source = [], None
    if cfg.init_from and resumed is None:
        skipped = init_weights_from(policy, cfg.init_from)
        source = load_checkpoint(cfg.init_from, expect=("fingerprint",))["fingerprint"]
        if main_rank:
            print(f"initialised from {cfg.init_from}; not taken: {skipped}", file=sys.stderr)
    if cfg.train.fold_reader and resumed is None:  # the paper's wiring from the reader variant
        if not cfg.init_from:
            raise SystemExit("train.fold_reader=true needs init_from=<a context=command run's "
                             "checkpoint>")
        losses = fold_reader_from(policy, cfg.init_from, train_prompts,
                                  student_hidden=cfg.train.fold_hidden, steps=cfg.train.fold_steps,
                                  noise=cfg.train.fold_noise, seed=cfg.seed)
        if main_rank:
            print(f"reader folded into the input MLP: distillation loss {losses[0]:.4f} -> "
                  f"{losses[-1]:.4f}", file=sys.stderr)
    if cfg.train.freeze_backbone:  # only g, the reader (and psi) learn; BC still flows through
        # an oracle backbone takes the command: z can enter it only through the reader
        if source is not None and (source["context"] or "command") != cfg.context:
            raise SystemExit(f"train.freeze_backbone=true needs a backbone trained for "
                             f"context={cfg.context}, and {cfg.init_from} does not hold one: "
                             "use context=command or freeze_backbone=false")
        policy.backbone.requires_grad_(False)
    # A fresh reasoner (not resumed, not taken from an earlier language stage) is calibrated
    # and its reader pretrained; a taken one keeps the statistics its reader was fitted on.
    fresh_reasoner = not cfg.init_from or "reasoner.z_mean" in skipped
    if cfg.stage == "loop" and source is not None and source["stage"] == "language":
        policy.feedback.start_silent()  # continue the language stage exactly: f = 0 at first
    if cfg.stage != "oracle" and resumed is None and fresh_reasoner:
        calibrate_reasoner(policy, progress=progress)
        losses = pretrain_reader(policy, train_prompts, steps=cfg.train.reader_pretrain_steps,
                                 lr=cfg.train.reader_lr, weight_decay=cfg.train.weight_decay,
                                 seed=cfg.seed, progress=progress)
        if losses and main_rank:
            print(f"reader pretrained: loss {losses[0]:.4f} -> {losses[-1]:.4f}", file=sys.stderr)
    expert = make_expert(config=expert_config, env_config=envs[cfg.env.team_sizes[0]].config,
                         relabel=True)

    # collector and buffer, one per team size and rank (the scratch memmaps are rebuilt;
    # checkpoints hold the durable copy)
    shutil.rmtree(out_dir / "buffer" / rank_dir, ignore_errors=True)
    slice_steps = cfg.buffer.slice_reasoning_steps * cfg.env.reason_every
    batch_slices = cfg.buffer.batch_slices
    if cfg.stage == "oracle":  # no recurrence, no z: as many fleet-steps, each drawn alone
        slice_steps, batch_slices = 1, batch_slices * slice_steps
    buffers = {n: make_buffer(capacity=cfg.buffer.capacity, slice_steps=slice_steps,
                              batch_slices=batch_slices,
                              scratch_dir=out_dir / "buffer" / rank_dir / f"N{n}") for n in envs}
    store_feedback = cfg.stage == "loop"
    flown = balance_classes(train_prompts)  # every class as often (Hold has 13 prompts)
    if cfg.collector.workers == 0:
        collectors = {n: DAggerCollector(env=envs[n], learner=policy, expert=expert,
                                         buffer=buffers[n], prompts=flown,
                                         episode_steps=steps, store_feedback=store_feedback)
                      for n in envs}
    else:  # torchrl MultiSyncCollector workers; seeds move on with the rank and the epoch
        epoch0 = resumed["epoch"] if resumed is not None else 0
        collectors = {n: MultiProcessDAggerCollector(
            config=envs[n].config, workers=cfg.collector.workers, learner=policy, expert=expert,
            buffer=buffers[n], prompts=flown, episode_steps=steps,
            store_feedback=store_feedback,
            seed=cfg.seed + 1_000_003 * dist.rank + 10_007 * epoch0 + 101 * n) for n in envs}

    # loss and optimiser
    # psi has its own learning rate (train.feedback_lr): the LM is very sensitive to f
    psi = {id(q) for q in policy.feedback.parameters()} if policy.feedback is not None else set()
    groups = [{"params": [q for q in policy.parameters() if q.requires_grad and id(q) not in psi]}]
    if psi:
        groups.append({"params": list(policy.feedback.parameters()), "lr": cfg.train.feedback_lr})
    optimizer = torch.optim.AdamW(groups, lr=cfg.train.lr, weight_decay=cfg.train.weight_decay)
    total_updates = cfg.train.epochs * cfg.train.updates_per_epoch
    scheduler = torch.optim.lr_scheduler.CosineAnnealingLR(optimizer, T_max=max(1, total_updates))
    trainer = TBPTTTrainer(policy=policy, optimizer=optimizer, scheduler=scheduler,
                           slice_steps=slice_steps, a_max=cfg.env.a_max,
                           grad_clip=cfg.train.grad_clip,
                           aux_weight=0.0 if cfg.stage == "oracle" else cfg.train.aux_weight,
                           wrap=functools.partial(wrap_ddp, info=dist) if dist.distributed else None)
    gen = torch.Generator().manual_seed(cfg.seed + 1_000_003 * dist.rank)  # each rank its data
    start_epoch = 0
    if resumed is not None:
        policy.load_state_dict(resumed["policy"])
        optimizer.load_state_dict(resumed["optimizer"])
        scheduler.load_state_dict(resumed["scheduler"])
        beta.load_state_dict(resumed["beta"])
        folder = checkpoints.buffer_folder(resumed["buffer_dir"])
        local = resumed if main_rank else load_checkpoint(folder / "state.pt",
                                                          expect=("generator", "rng"))
        gen.set_state(local["generator"])
        set_rng_state(local["rng"])
        for n, c in collectors.items():
            c.next_traj = local["next_traj"][str(n)]
            load_buffer(buffers[n], folder / f"N{n}.safetensors")
        start_epoch = resumed["epoch"]
        if cfg.train.epochs != resumed["config"]["train"]["epochs"]:
            plan_resumed_schedule(optimizer, scheduler, total=max(1, total_updates),
                                  done=start_epoch * cfg.train.updates_per_epoch)
        if main_rank:
            print(f"resumed {out_dir} at epoch {start_epoch}", file=sys.stderr)
    logger = (make_logger(cfg.logger.backend, out_dir=out_dir, project=cfg.logger.project,
                          run_id=(resumed or {}).get("wandb_run_id"))
              if main_rank else None)
    if logger is not None and resumed is None:
        logger.log_hparams(flat_config(OmegaConf.to_container(cfg, resolve=True)))
    history = {}  # this process's scalars, for training_curves.png without a CSV log

    def log(metrics: dict, step: int) -> None:
        for k, v in metrics.items():
            history.setdefault(k, []).append((step, float(v)))
            if logger is not None:
                logger.log_scalar(k, float(v), step=step)

    def checkpoint(epoch: int) -> None:
        # Every rank writes its buffers and RNG state into buffer-<epoch>/rank<r>; rank 0's
        # atomic rename of last.pt, after all of them, is what commits the checkpoint.
        name = f"buffer-{epoch:05d}"
        folder = checkpoints.buffer_folder(name)
        for n, b in buffers.items():
            save_buffer(b, folder / f"N{n}.safetensors")
        local = {"generator": gen.get_state(), "rng": rng_state(),
                 "next_traj": {str(n): c.next_traj for n, c in collectors.items()}}
        if not main_rank:
            save_checkpoint(folder / "state.pt", local)
        barrier(dist)
        if main_rank:
            checkpoints.commit({
                "fingerprint": fingerprint, "epoch": epoch, "policy": policy.state_dict(),
                "optimizer": optimizer.state_dict(), "scheduler": scheduler.state_dict(),
                "beta": beta.state_dict(), **local, "buffer_dir": name,
                "config": OmegaConf.to_container(cfg, resolve=True),
                "wandb_run_id": logger_run_id(logger)})
        barrier(dist)

    # training loop
    bar = tqdm(range(start_epoch, cfg.train.epochs), desc=f"train ({cfg.stage})", unit="epoch",
               disable=not progress, initial=start_epoch, total=cfg.train.epochs)
    for epoch in bar:
        t0 = time.time()
        collected = [c.collect(beta=beta.beta, generator=gen, progress=progress)
                     for c in collectors.values()]
        t_collect = time.time() - t0
        losses = []
        for u in range(cfg.train.updates_per_epoch):
            n = list(buffers)[u % len(buffers)]
            losses.append(trainer.step(buffers[n].sample()))
        step = (epoch + 1) * cfg.train.updates_per_epoch
        loss = sum(m["loss"] for m in losses) / len(losses)
        aux = [m["aux_loss"] for m in losses if m["aux_loss"] is not None]
        if aux:
            log({"train/aux_loss": sum(aux) / len(aux)}, step)
        log({"train/loss": loss, "train/beta": beta.beta, "train/lr": losses[-1]["lr"],
             "train/learner_share": sum(c["learner_share"] for c in collected) / len(collected),
             "time/collect_s": t_collect, "time/update_s": time.time() - t0 - t_collect}, step)
        bar.set_postfix(loss=f"{loss:.3f}", beta=f"{beta.beta:.2f}")
        if (epoch + 1) % cfg.eval.every == 0:
            val = evaluate(policy, val_prompts, env_config=eval_config, duration=cfg.eval.duration,
                           settle_window=cfg.eval.settle_window, progress=progress)["summary"]
            lowered = beta.update(val)
            log({f"eval/{k}": v for k, v in val.items() if isinstance(v, (int, float))}
                | {"eval/beta_lowered": float(lowered)}, step)
            if main_rank:  # every rank flies the same validation, so beta moves in step
                print(f"epoch {epoch + 1}: loss {loss:.3f}, val heading error "
                      f"{val['heading_error_deg']}, fragments {val['fragments']}, "
                      f"beta {beta.beta:.2f}", file=sys.stderr)
        if (epoch + 1) % cfg.checkpoint.every == 0 or epoch + 1 == cfg.train.epochs:
            checkpoint(epoch + 1)

    # evaluation on test prompts of the trained classes (rank 0; the weights are the same)
    for c in collectors.values():
        if isinstance(c, MultiProcessDAggerCollector):
            c.shutdown()
    if main_rank:
        final = evaluate(policy, test_prompts, env_config=eval_config,
                         duration=cfg.eval.final_duration, settle_window=cfg.eval.settle_window,
                         progress=progress)
        summary = {"stage": cfg.stage, "policy": cfg.policy.name,
                   "engine": None if cfg.stage == "oracle" else cfg.engine.name,
                   **final["summary"], "wall_s": time.time() - t_start,
                   "peak_rss_gb": peak_rss_gb(),
                   "engine_dtype": engine and dtype_name(engine.dtype),
                   "compute_dtype": dtype_name(policy.backbone.compute_dtype)}
        write_json_atomic(out_dir / "metrics.json", {"summary": summary,
                                                     "per_flight": final["per_flight"]})
        scalars = out_dir / "logs" / "scalars"  # the CSV log spans every resume of the run
        save_figure(training_curves(read_scalars(scalars) if scalars.is_dir() else history,
                                    title=f"{out_dir.name}: {cfg.stage}, {cfg.policy.name}"),
                    out_dir / "training_curves.png")

    # shutdown
    for env in envs.values():
        env.close()
    if dist.distributed:  # DDP keeps the replicas equal: each rank says what it holds
        total = sum(float(p.double().sum()) for p in policy.parameters() if p.requires_grad)
        print(f"rank {dist.rank}/{dist.world_size}: parameter sum {total:.12e}", file=sys.stderr)
    barrier(dist)
    shutdown(dist)
    if main_rank:
        print(f"wrote {ckpt_path} and {out_dir / 'metrics.json'}", file=sys.stderr)
        print(json.dumps(summary))


if __name__ == "__main__":
    main()

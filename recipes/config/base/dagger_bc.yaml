# Every setting of recipes/dagger_bc.py: the base of dagger_bc.yaml (the CPU defaults) and of
# dagger_bc_paper.yaml (the paper's scale).
defaults:
  # reasoning engine: tiny | smollm2 | gemma3-270m | qwen3-0.6b | qwen3-1.7b | qwen3-4b | hf
  - /engine: gemma3-270m
  # backbone: mast | gnn | mlp | nocomm (ablation: r_c = 0) | language_only (ablation)
  - /backbone: mast
  # the policy around the backbone (goal token g, feedback psi, context path, reader):
  # compass (the released policy) | paper (the paper's g)
  - /model: compass
  # the programs the LM reads: cue (prompt and cue, no thinking) | paper (64 sampled
  # 160-token thinking traces per prompt)
  - /traces: cue
  # the env's physics: dt, a_max, r_c, density, init_speed (compass_rl/conf/env/physics.yaml)
  - /env: physics
  # expert that labels every state: neighbour (every term observable at r_c) | paper (the
  # paper's centralised oracle)
  - /expert: neighbour
  - _self_
  # one stage of the curriculum (preset/<name>.yaml: oracle | reader | language | loop), its
  # settings over these; null: none (stage= and the keys below alone)
  - /preset: null

# curriculum (every stage of `curriculum` in order, each into out_dir/<stage>: the method) |
# oracle (true command as context) | language (z with f at rest) | loop (full feedback loop)
stage: curriculum
# the stage presets stage=curriculum runs in order, each started from the one before (the
# first from init_from); a finished stage is not rerun, a killed one resumes
curriculum: [oracle, reader, language, loop]
# checkpoint of another stage to start from (weights only; an empty backbone.encoder_hidden
# takes its input MLP's widths); a model.context=latent run from a model.context=command run
# distils the reader and folds it into the input MLP (compass_rl.training.fold); null: fresh weights
init_from: null
# continue this run (out_dir) from its newest readable checkpoint (none yet: start it)
resume: false
# run folder: checkpoints, logs, buffer, final metrics
out_dir: outputs/train/${stage}-${backbone.name}-${engine.name}
# seed of weights, prompts, initial conditions and mixing
seed: 0
# autocast dtype of the backbone, reader and psi (weights stay float32): auto (bfloat16 on
# CUDA and on CPUs with AMX or AVX512-BF16, else float32) | float32 | bfloat16; the LM's
# dtype is engine.dtype
compute_dtype: auto
# progress bars
progress: true

data:
  # corpus classes to train on (the paper's seven training classes)
  classes: [plain, abbreviation, opposite, map, clock, numeric, hold]
  # training prompts drawn per class from the train split (seeded per class, spread evenly
  # over the rose sectors; Hold has 13); null: all; a mapping {class: count} naming every
  # class gives each its own
  prompts_per_class: 192
  # validation prompts per class (fixed; they steer beta)
  val_prompts_per_class: 2
  # test prompts per class for the final evaluation (never trained on; 16: the 102 test
  # flights every stage and released policy is scored on, Hold has 6)
  test_prompts_per_class: 16
  # seed of the corpus split and the draws
  corpus_seed: 0

env:
  # team sizes trained on, one fleet batch each per epoch (paper: 32 and 64)
  team_sizes: [32, 64]
  # fleets per team size per epoch (each under its own training prompt)
  fleets: 4
  # episode length [s] (paper: 10)
  episode_seconds: 10.0
  # control steps per reasoning step (10: 1 Hz reasoning at 10 Hz control)
  reason_every: 10

dagger:
  # beta of the first epoch (1: the expert flies)
  start: 1.0
  # factor applied to beta after a validation the learner passes (a slower decay leaves the
  # learner too few epochs flying alone to learn to answer crowding: docs/training.md)
  decay: 0.5
  # median settled heading error [deg] the learner must reach alone to lower beta
  keep_up_heading_deg: 10.0
  # fragments the learner may have (median) to lower beta (the learner must fly its own
  # splits to be relabelled on them)
  keep_up_fragments: 16

buffer:
  # fleet-steps kept per team size (oldest dropped)
  capacity: 20000
  # reasoning steps per TBPTT slice (slice = this x env.reason_every control steps)
  slice_reasoning_steps: 2
  # slices per update (stage=oracle draws as many fleet-steps one by one: no recurrence)
  batch_slices: 4

train:
  # epochs: one DAgger round + updates_per_epoch updates each (paper: 200)
  epochs: 30
  # gradient updates per epoch
  updates_per_epoch: 25
  # AdamW learning rate, cosine-annealed to 0 over the run's updates (paper: 1e-4; 1e-3 fits
  # the CPU budget)
  lr: 1.0e-3
  # the backbone's rate (cosine-annealed like lr); 0 keeps the backbone of init_from fixed
  # (g, the reader and psi learn through it); null: lr
  backbone_lr: null
  # the rate of g, its learned tokens and layer vectors (cosine-annealed like lr); 0 keeps
  # them where the reader pretraining (or init_from) left them; null: lr
  goal_lr: null
  # the feedback adapter psi's rate (cosine-annealed like lr): the LM is very sensitive to f
  feedback_lr: 1.0e-5
  # AdamW weight decay (paper: 1e-4)
  weight_decay: 1.0e-4
  # max gradient norm
  grad_clip: 1.0

loss:
  # weight of loss_aux: the command reader on z against the commanded velocity (0: BC alone)
  aux_weight: 10.0
  # the reader's fit (its pretraining and loss_aux) adds this weight times the KL divergence
  # from the command's anchor weights (the two anchors around its heading, or stop) to the
  # anchors' softmax; 0: the squared error of the read command alone
  reader_kl_weight: 1.0
  # backbone=language_only: BC reads the z each robot flew with, stored by the collector,
  # instead of encoding every robot's neighbour text again, and g stays at its start; an
  # update then costs no LM pass (needs aux_weight=0); false: g learns and every update
  # re-encodes the text (the paper's ablation)
  replay_z: false

pretrain:
  # updates of g and the reader on the auxiliary task alone before the first flight (a
  # fresh reasoner only; 0: none)
  steps: 2000
  # their AdamW learning rate (constant)
  lr: 1.0e-3
  # distillation steps of the fold (batches of 512 noisy z; a model.context=latent run from a
  # model.context=command run), the rate cosine-annealed from 1e-3
  fold_steps: 10000

eval:
  # validation every this many epochs (also when beta may drop)
  every: 2
  # robots per evaluation flight
  n_agents: 64
  # validation flight length [s]
  duration: 20.0
  # final test flight length [s]; 0: no test flights (the curriculum's stages before the
  # last fly none unless eval.final_duration is given)
  final_duration: 30.0
  # metrics over the last settle_window seconds
  settle_window: 10.0
  # seed of the test prompts' draw and of the test and validation flights' initial
  # conditions; null: the run's seed (another seed with eval.seed=0 flies seed 0's flights)
  seed: null

collector:
  # collector processes per team size (torchrl MultiSyncCollector); 0: collect in this process
  # (under torchrun every rank collects, over nccl with CUDA, else gloo)
  workers: 0

checkpoint:
  # write a checkpoint every this many epochs (and at the end)
  every: 5

logger:
  # where the run's scalars, final figures and test metrics go: csv (out_dir/logs: scalars/,
  # media/ with the figures and GIF, summary.json with the test metrics) | wandb (a run under
  # out_dir/wandb, offline unless WANDB_MODE says otherwise: the scalars, the figures and GIF
  # under final/, the test metrics in its summary under test/) | none
  backend: csv
  # wandb project
  project: compass_rl
  # at the end, fly the first test prompt once more on its own and draw it: test_flight.png
  # (the headline figure) and test_flight.gif in out_dir, both handed to the logger beside
  # training_curves.png; false: only training_curves.png
  test_flight: true
  # wandb: also keep the final checkpoint (checkpoints/last.pt) in the run as a model artifact
  # (an offline run uploads it with wandb sync)
  checkpoint_artifact: false

hydra:
  run:
    # hydra's run folder is the current one: the recipe creates out_dir once the run is
    # accepted and records its config in out_dir/.hydra/ (a refused command creates none)
    dir: .
  sweep:
    # -m: the jobs' parent folder
    dir: ${out_dir}
    # -m: each job's folder under it, out_dir/<job number>
    subdir: ${hydra.job.num}
  # no .hydra/ from hydra itself
  output_subdir: null
  job:
    # run in the folder it was started from (paths stay relative to it)
    chdir: false

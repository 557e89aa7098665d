# Every setting of recipes/dagger_bc.py: the base of dagger_bc.yaml (the CPU defaults) and of
# dagger_bc_paper.yaml (the paper's scale).
defaults:
  # reasoning engine: tiny | smollm2 | gemma3-270m | qwen3-0.6b | qwen3-1.7b | qwen3-4b | hf
  - /engine: gemma3-270m
  # backbone: mast | gnn | mlp | nocomm (ablation: r_c = 0) | language_only (ablation)
  - /policy: mast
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
# how z enters the backbone: latent (the paper: z into its input MLP) | command (the reader
# variant: z -> the reader's estimate of the commanded velocity -> a backbone of the oracle's
# shape)
context: latent
# checkpoint of another stage to start from (weights only; an empty policy.encoder_hidden
# takes its input MLP's widths; stage=curriculum: the first stage's start); null: fresh weights
init_from: null
# continue this run (out_dir) from its newest readable checkpoint (none yet: start it)
resume: false
# run folder: checkpoints, logs, buffer, final metrics
out_dir: outputs/train/${stage}-${policy.name}-${engine.name}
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
  # over the rose sectors; Hold has 13); null: all
  prompts_per_class: 192
  # counts for the classes named, in place of prompts_per_class, e.g. {numeric: 960}; null: none
  prompts_by_class: null
  # phrasings a training fleet reads: robot i reads phrasing i mod M, the fleet's prompt and
  # M - 1 other training prompts of the same command (heading and speed), as the diversity
  # experiment flies them; 1: every robot reads the fleet's prompt
  phrasings_per_fleet: 1
  # validation prompts per class (fixed; they steer beta)
  val_prompts_per_class: 2
  # test prompts per class for the final evaluation (never trained on; 16: the 102 test
  # flights every stage and released policy is scored on, Hold has 6)
  test_prompts_per_class: 16
  # seed of the corpus split and the draws
  corpus_seed: 0

traces:
  # trace store of this engine (missing traces are generated)
  dir: outputs/traces/${engine.name}
  # traces per prompt; robot i reads trace i mod k (paper: 64)
  k: 1
  # sampling seed (part of the trace key)
  seed: 0
  # multiple-choice wrapper: 8 or 16
  rose: 8
  # fixed text the program ends with after the trace, before f and g ("": none)
  cue: The fleet should fly
  # sample missing traces of several prompts of one length per generate call (faster at
  # small k; a regenerated entry then matches the original only up to float rounding)
  mix_prompts: false
  sampling:
    # softmax temperature (paper: 0.6)
    temperature: 0.6
    # nucleus mass (paper: 0.95)
    top_p: 0.95
    # top-k cut (paper: 20)
    top_k: 20
    # thinking length in tokens (paper: 160; 0: no thinking, the default: the embedded LMs'
    # sampled traces make z read worse, see docs/results.md#thinking-traces)
    max_new_tokens: 0

prefix_cache:
  # bound on the stored keys and values of the programs, each with its kept rest token [GB]:
  # programs are then encoded when first read and the least recently read give their slots
  # up; null: every program is encoded up front (refused when that exceeds the device's memory)
  budget_gb: null

env:
  # team sizes trained on, one fleet batch each per epoch (paper: 32 and 64)
  team_sizes: [32, 64]
  # fleets per team size per epoch (each under its own training prompt)
  fleets: 4
  # episode length [s] (paper: 10)
  episode_seconds: 10.0
  # control period [s] (paper: 0.1)
  dt: 0.1
  # control steps per reasoning step (10: 1 Hz reasoning at 10 Hz control)
  reason_every: 10
  # acceleration limit [m/s^2]
  a_max: 5.0
  # communication radius of the observation [m]
  r_c: 4.0
  # initial density [robots per m^2]
  density: 0.25
  # initial velocity components uniform in [-init_speed, init_speed] [m/s]
  init_speed: 5.0

dagger:
  # beta of the first epoch (1: the expert flies)
  start: 1.0
  # factor applied to beta after a validation the learner passes (a slower decay leaves the
  # learner too few epochs flying alone to learn to answer crowding: docs/training.md)
  decay: 0.5
  # lowest beta
  minimum: 0.0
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
  # AdamW learning rate, cosine-annealed to 0 (paper: 1e-4; 1e-3 fits the CPU budget)
  lr: 1.0e-3
  # AdamW weight decay (paper: 1e-4)
  weight_decay: 1.0e-4
  # max gradient norm
  grad_clip: 1.0
  # width of the feedback adapter's hidden layer
  feedback_hidden: 256
  # AdamW learning rate of the backbone (cosine-annealed like train.lr); null: train.lr
  backbone_lr: null
  # AdamW learning rate of g, its learned tokens and layer vectors in the BC updates
  # (cosine-annealed like train.lr); null: train.lr; 0 keeps them where the reader
  # pretraining (or init_from) left them, while the reader and the backbone learn
  goal_lr: null
  # keep the backbone of init_from fixed (stage language or loop): g, the reader and psi
  # learn, the BC loss reaches them through it; false: the backbone learns too (the paper)
  freeze_backbone: false
  # policy=language_only: the BC updates read the z each robot flew with, stored by the
  # collector, instead of encoding every robot's neighbour text again, and g stays at its
  # start (goal_init); an update then costs no LM pass (needs aux_weight=0). false: g
  # learns and every update re-encodes the text (the paper's ablation)
  replay_z: false
  # AdamW learning rate of the feedback adapter psi (cosine-annealed like train.lr)
  feedback_lr: 1.0e-5
  # text whose last token's embedding f rests at: f = rest + psi(pi), and f = rest in the
  # language stage ("": 0, the paper's psi; f = 0 is a singular point of the LM's RMSNorm)
  feedback_rest: "."
  # learned tokens after f in every reasoning step; z is read at the last, g (1: the paper's
  # single goal token; m > 1 adds m - 1 learned positions and m - 1 tokens to each LM pass)
  goal_tokens: 1
  # text whose last token's embedding g starts at ("": a random direction at the scale of the
  # LM's tokens, drawn from seed)
  goal_init: ""
  # g also learns one vector per LM layer after the first, added to its residual stream
  # before that layer in units of that state's root-mean-square (deep prompt tuning; they
  # start at 0, the LM stays frozen and the programs' cached keys and values stay valid).
  # false: the paper's g, at the input only
  deep_goal: false
  # width of the command reader's hidden layer (the auxiliary z -> commanded-velocity head)
  reader_hidden: 256
  # reader output: 0 (regress the command) | K (softmax mix of K headings 360/K apart and
  # stop; 16 resolves Clock's 30 deg steps)
  reader_anchors: 16
  # weight of the auxiliary loss: reader(z) against the commanded velocity (0: off)
  aux_weight: 10.0
  # the reader's fit (its pretraining and the auxiliary loss) adds this weight times the KL
  # divergence from the command's anchor weights (the two anchors around its heading, or
  # stop) to the anchors' softmax; 0: the squared error of the read command alone
  reader_kl_weight: 0.0
  # updates of g and the reader on the auxiliary task alone before the first flight
  reader_pretrain_steps: 2000
  # AdamW learning rate of that pretraining
  reader_lr: 1.0e-3
  # its schedule over the steps: constant (reader_lr throughout) | cosine (annealed to 0)
  reader_schedule: constant
  # warn when that pretraining ends above this loss (mean of its last 50 steps), the level
  # above which a fit misreads most commands (docs/training.md); 0: never warn
  reader_warn_loss: 0.1
  # start a context=latent run from the reader variant (init_from a context=command run): its
  # anchor reader is distilled into an MLP and folded, with the oracle's input MLP, into this
  # backbone's input MLP (compass_rl.fold), whose widths are then set to hold it
  # (policy.encoder_hidden: [reader_hidden + 2 obs, fold_hidden + 2 obs, hidden]; with
  # fold_gate two more of 6 + 2 obs before hidden)
  fold_reader: false
  # second hidden width of the distilled reader
  fold_hidden: 512
  # distillation steps (batches of 512 noisy z)
  fold_steps: 10000
  # their learning rate (1e-3): constant | cosine (annealed to 0 over the steps)
  fold_schedule: cosine
  # largest std of the noise added to z in distillation (z is standardised)
  fold_noise: 1.0
  # share of each distillation batch drawn as a blend of two programs' z (weights uniform
  # in [0, 1]) before the noise, so the student also follows the reader between programs
  fold_mix: 1.0
  # what the distilled reader is fitted to: command (the reader's 3-number output) | weights
  # (its K + 1 anchor weights, the softmax of its scores; the fitted weights are then mapped
  # through the anchor table, so the fold is the same MLP either way)
  fold_target: command
  # put a stop gate between the distilled reader and the oracle's input MLP, as two more GELU
  # layers of the input MLP (compass_rl.fold.stop_gate): a command read with a speed share
  # near 0 reaches the oracle's layers as exactly stop, one at cruise speed unchanged
  fold_gate: true

eval:
  # validation every this many epochs (also when beta may drop)
  every: 2
  # robots per evaluation flight
  n_agents: 64
  # validation flight length [s]
  duration: 20.0
  # final test flight length [s]
  final_duration: 30.0
  # metrics over the last settle_window seconds
  settle_window: 10.0
  # seed of the test prompts' draw and of the test and validation flights' initial
  # conditions; null: the run's seed (another seed with eval.seed=0 flies seed 0's flights)
  seed: null

collector:
  # collector processes per team size (torchrl MultiSyncCollector); 0: collect in this process
  workers: 0

distributed:
  # process-group backend under torchrun: auto (nccl with CUDA, else gloo) | gloo | nccl
  backend: auto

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

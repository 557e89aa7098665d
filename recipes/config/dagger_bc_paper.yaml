# The paper's scale, for a GPU: python recipes/dagger_bc.py --config-name dagger_bc_paper
defaults:
  # everything else as dagger_bc.yaml
  - base/dagger_bc@_here_
  - override hydra/job_logging: tqdm
  # the paper's reasoning engine, read at ell = 27
  - override engine: qwen3-1.7b
  # the paper's centralised oracle
  - override expert: paper
  - _self_

# the full loop
stage: loop
# z straight into the backbone's input MLP, as the paper
context: latent

data:
  # the seven training classes of the corpus table
  classes: [plain, abbreviation, opposite, map, clock, numeric, hold]
  # every training prompt
  prompts_per_class: null

traces:
  # one trace per robot
  k: 64
  # the program ends with the trace, as the paper
  cue: ""
  sampling:
    # the paper's thinking length
    max_new_tokens: 160

prefix_cache:
  # programs are encoded on demand: every program at once would be terabytes (7,255 prompts
  # x 64 traces of ~220 tokens, ~24 MB each on qwen3-1.7b in bf16); one round flies 16 fleets
  # of 32 and of 64 robots, each robot on its own trace: 1,536 programs, ~37 GB
  budget_gb: 40

env:
  # fleets per team size per epoch
  fleets: 16

train:
  # the paper's epochs and learning rate
  epochs: 200
  # AdamW learning rate (paper), psi included
  lr: 1.0e-4
  # the paper's optimiser has one learning rate
  feedback_lr: 1.0e-4
  # no auxiliary command loss and no reader pretraining (the paper trains on BC alone)
  aux_weight: 0.0
  # no updates before the first flight
  reader_pretrain_steps: 0

engine:
  # the GPU when there is one (the env, backbone, reader and psi follow the LM)
  device: auto

hydra:
  # shared config groups (expert/) shipped with the package
  searchpath:
    - pkg://compass_rl.conf

# The paper's scale, for a GPU: python recipes/dagger_bc.py --config-name dagger_bc_paper
defaults:
  # everything else as dagger_bc.yaml
  - base/dagger_bc@_here_
  - override hydra/job_logging: tqdm
  # the paper's reasoning engine, read at ell = 27
  - override engine: qwen3-1.7b
  # the paper's centralised oracle
  - override expert: paper
  # the paper's g: from a random direction, at the LM's input only
  - override model: paper
  # 64 sampled 160-token thinking traces per prompt, no cue
  - override traces: paper
  - _self_

# the full loop
stage: loop

data:
  # the seven training classes of the corpus table
  classes: [plain, abbreviation, opposite, map, clock, numeric, hold]
  # every training prompt
  prompts_per_class: null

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

loss:
  # no auxiliary command loss (the paper trains on BC alone)
  aux_weight: 0.0

pretrain:
  # no updates before the first flight
  steps: 0

engine:
  # the GPU when there is one (the env, backbone, reader and psi follow the LM)
  device: auto

hydra:
  # shared config groups (expert/) shipped with the package
  searchpath:
    - pkg://compass_rl.conf

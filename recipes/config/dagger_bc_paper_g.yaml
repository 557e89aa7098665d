# The paper's goal token: g at the LM's input alone, without a vector per layer; every other
# setting and the curriculum as dagger_bc.yaml (the released policy):
#   python recipes/dagger_bc.py --config-name dagger_bc_paper_g out_dir=outputs/train/paper_g
defaults:
  - base/dagger_bc@_here_
  - override hydra/job_logging: tqdm
  - _self_

model:
  goal:
    # the paper's g
    deep: false

hydra:
  # shared config groups (expert/) shipped with the package
  searchpath:
    - pkg://compass_rl.conf

# Behaviour cloning of the centralised expert with DAgger relabelling and truncated BPTT.
#   python recipes/dagger_bc.py stage=oracle backbone=mast
#   python recipes/dagger_bc.py stage=language engine=smollm2 init_from=<oracle run>/checkpoints/last.pt
# Every key, with what it does: base/dagger_bc.yaml.
defaults:
  # every setting, at the CPU defaults
  - base/dagger_bc@_here_
  - override hydra/job_logging: tqdm
  - _self_

hydra:
  # shared config groups (expert/) shipped with the package
  searchpath:
    - pkg://compass_rl.conf

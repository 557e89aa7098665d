# @package _global_
# Stage 2, a curriculum aid: the reader variant. The LM's z at g is read by a 16-anchor
# reader into the commanded velocity, which the oracle's frozen backbone flies; g, its
# per-layer vectors and the reader are fitted first on the command alone (2000 steps), then
# with BC and the auxiliary loss. The next stage folds this reader into the paper's wiring.
# z, read at g with f at rest
stage: language
# z -> the reader's command estimate -> the oracle's backbone
context: command
dagger:
  # the expert flies half of the first epoch's actions
  start: 0.5
train:
  # ten DAgger rounds after the reader's pretraining
  epochs: 10
  # the reader and g learn at 3e-4 after their pretraining
  lr: 3.0e-4
  # the oracle's flocking stays as it was learnt; only g, the reader and psi learn
  freeze_backbone: true
  # g starts at this token's embedding, which fits g and the reader from any seed (a random
  # direction fails from some)
  goal_init: " toward"
  # the reader's fit adds the KL term on its anchor weights, which reads every stop phrasing
  # as stop
  reader_kl_weight: 1.0
  # g's vector per LM layer (deep prompt tuning on the frozen LM): reads the command right
  # far more often than g at the input alone (docs/ablations.md)
  deep_goal: true

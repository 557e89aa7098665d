# @package _global_
# Stage 2, a curriculum aid: the reader variant. The LM's z at g is read by a 16-anchor
# reader into the commanded velocity, which the oracle's frozen backbone flies; g, its
# per-layer vectors and the reader are fitted first on the command alone (pretrain.steps),
# then with BC and the auxiliary loss. The next stage folds this reader into the paper's
# wiring.
# z, read at g with f at rest
stage: language
model:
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
  backbone_lr: 0.0

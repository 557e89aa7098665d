# @package _global_
# Stage 3: the paper's wiring, h0 = MLP([z || x]), with f at rest. It starts from the reader
# variant, whose reader is distilled and folded into the backbone's input MLP (a curriculum
# aid: the paper's architecture, initialised to fly as the reader variant does), then trains
# by BC alone with every weight learning.
# z, read at g with f at rest
stage: language
model:
  # z straight into the backbone's input MLP, as the paper
  context: latent
dagger:
  # the expert flies a quarter of the first epoch's actions
  start: 0.25
train:
  # four DAgger rounds after the fold
  epochs: 4
  # the paper's learning rate
  lr: 1.0e-4
  # the backbone learns at a tenth of that, so fitting z does not unlearn the oracle's flocking
  backbone_lr: 1.0e-5
loss:
  # BC alone, as the paper
  aux_weight: 0.0

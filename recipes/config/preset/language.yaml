# @package _global_
# Stage 3: the paper's wiring, h0 = MLP([z || x]), with f at rest. It starts from the reader
# variant, whose reader is distilled and folded into the backbone's input MLP (a curriculum
# aid: the paper's architecture, initialised to fly as the reader variant does), then trains
# by BC alone with every weight learning.
# z, read at g with f at rest
stage: language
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
  # BC alone, as the paper
  aux_weight: 0.0
  # fold the reader of init_from into the input MLP, with the stop gate (train.fold_gate)
  fold_reader: true
  # g's start, as the reader stage (init_from then sets g itself)
  goal_init: " toward"
  # the reader's fit, as the reader stage (used by the fold's anchor table)
  reader_kl_weight: 1.0
  # g's vector per LM layer, carried over from the reader stage
  deep_goal: true

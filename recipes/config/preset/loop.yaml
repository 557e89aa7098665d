# @package _global_
# Stage 4: the full loop, f = rest + psi(pi) refreshed at 1 Hz, TBPTT through the LM, BC
# alone, every weight learning: the flown policy.
stage: loop
# z straight into the backbone's input MLP, as the paper
context: latent
dagger:
  # the expert flies half of the first epoch's actions
  start: 0.5
buffer:
  # TBPTT slices through the LM cost memory: 2 slices per update, 4000 fleet-steps kept
  batch_slices: 2
  capacity: 4000
train:
  epochs: 2
  updates_per_epoch: 10
  # the paper's learning rate; the backbone at a tenth of it, as in the language stage
  lr: 1.0e-4
  backbone_lr: 1.0e-5
  # BC alone, as the paper
  aux_weight: 0.0
  goal_init: " toward"
  reader_kl_weight: 1.0
  deep_goal: true

# @package _global_
# Stage 4: the full loop, f = rest + psi(pi) refreshed at 1 Hz, TBPTT through the LM, BC
# alone, every weight learning: the flown policy.
# the feedback loop closed
stage: loop
model:
  # z straight into the backbone's input MLP, as the paper
  context: latent
dagger:
  # the expert flies half of the first epoch's actions
  start: 0.5
buffer:
  # TBPTT slices through the LM cost memory: 2 slices per update
  batch_slices: 2
  # fleet-steps kept per team size
  capacity: 4000
train:
  # two DAgger rounds
  epochs: 2
  # ten TBPTT updates per round
  updates_per_epoch: 10
  # the paper's learning rate
  lr: 1.0e-4
  # the backbone at a tenth of it, as in the language stage
  backbone_lr: 1.0e-5
loss:
  # BC alone, as the paper
  aux_weight: 0.0

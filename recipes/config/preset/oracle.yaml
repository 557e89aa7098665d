# @package _global_
# Stage 1 of the curriculum: MAST flies on the true command (the upper bound of the language
# channel); its backbone is the start of every later stage. No LM.
# the true command (heading and speed) is the backbone's context
stage: oracle
train:
  # sixteen rounds: the flock holds one fragment under every command, the rate annealed to 0
  epochs: 16
  # two updates per collected fleet-step batch of the 8 fleets
  updates_per_epoch: 50

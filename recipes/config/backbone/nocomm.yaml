# No-communication ablation (paper): MAST with r_c = 0, every robot sees only itself.
defaults:
  # the typed schema (compass_rl/conf/schemas.py): an unknown key or a wrong type is refused
  - /compass_schema/backbone@_here_: nocomm
  - _self_

# backbone name
name: nocomm
# token width d
hidden: 256
# layers (no messages cross robots: each layer attends to the robot itself)
layers: 4
# communication radius [m]: 0 by definition of the ablation
r_c: 0.0
# neighbours a robot listens to (only itself with r_c = 0)
max_neighbors: 32
# neighbour structure: auto | dense (N x N) | sparse (neighbour lists) | block (dense attention
# within blocks of nearby robots, the fastest at large N); all compute the same function
neighbor_mode: auto
# N from which auto uses block (below it: dense)
sparse_from: 512
# hidden widths of the input MLP h0 = MLP([z || x]); []: one layer of width hidden
encoder_hidden: []
# initialisation seed
seed: 0
# attention heads (hidden / heads divisible by 4)
heads: 8
# rotary period lambda [m] (paper: 96)
wavelength: 96.0

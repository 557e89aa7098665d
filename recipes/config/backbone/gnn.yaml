# Message-passing GNN over the same r_c graph, hops and edge features as MAST.
defaults:
  # the typed schema (compass_rl/conf/schemas.py): an unknown key or a wrong type is refused
  - /compass_schema/backbone@_here_: gnn
  - _self_

# backbone name
name: gnn
# token width d
hidden: 256
# communication rounds (layers); every robot sees L hops
layers: 4
# communication radius [m] (paper: 4); 0: each robot sees only itself (no-communication ablation)
r_c: ${env.r_c}
# neighbours a robot listens to, nearest first, itself included (sparse path: O(N k) memory)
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

# The env the flight recipes fly in (fly.py, live.py, evaluate.py): the physics and the
# neighbour search.
# The fleet's size and seed are the recipe's own keys (n_agents, fleets, seed).
defaults:
  # dt, a_max, r_c, density, init_speed (env/physics.yaml, also training's)
  - physics
  - _self_

# neighbour search: auto | dense | sparse (cell lists, O(N k) memory)
neighbor_mode: auto
# N from which auto uses cell lists
sparse_from: 256
# torch device of the simulation
device: cpu

# The env the flight recipes fly in (fly.py, live.py, evaluate.py): the physics and the
# neighbour search.
# The fleet's size and seed are the recipe's own keys (n_agents, fleets, seed).

# control period [s] (paper: 0.1); live.py's target rate is 1 / dt at x1
dt: 0.1
# acceleration limit [m/s^2]; actions are norm-clipped to it
a_max: 5.0
# communication radius [m] (paper: 4); also the radius of the drawn graph and the fragments
r_c: 4.0
# initial density [robots per m^2] (paper: 0.25)
density: 0.25
# initial velocity components uniform in [-init_speed, init_speed] [m/s]
init_speed: 5.0
# neighbour search: auto | dense | sparse (cell lists, O(N k) memory)
neighbor_mode: auto
# N from which auto uses cell lists
sparse_from: 256
# torch device of the simulation
device: cpu

# The env's physics, shared by training (recipes/dagger_bc.py) and the flight recipes
# (env/flight.yaml adds the neighbour search and the simulation's device).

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

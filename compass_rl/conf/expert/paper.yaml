# The paper's centralised oracle: alignment to the fleet mean velocity, cohesion toward the
# fleet centroid (neither observable to a robot at r_c), tracking, repulsion.
defaults:
  # the typed schema (compass_rl/conf/schemas.py): an unknown key or a wrong type is refused
  - /compass_schema/expert@_here_: expert
  - _self_

# expert name (compass_rl.expert.EXPERTS)
name: paper
# alignment gain [1/s]
k_align: 1.0
# tracking gain [1/s]
k_track: 1.0
# cohesion pull at the nominal rim [m/s^2]
k_cohesion: 0.25
# peak repulsion [m/s^2]
k_repulsion: 6.0
# repulsion range [m]
d_repulsion: 3.0
# density of the nominal fleet radius [robots per m^2]
density: 0.25
# cohesion only for robots with a neighbour within this radius [m] (0: all, the paper)
cohesion_radius: 0.0
# neighbourhood of the alignment and cohesion means [m] (0: the fleet, the paper)
local_radius: 0.0

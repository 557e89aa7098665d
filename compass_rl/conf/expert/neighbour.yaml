# The neighbour-only expert: alignment to the neighbours' mean velocity within r_c, no
# centroid pull, a longer repulsion range. Every term of its label is observable to a
# robot at r_c, so a decentralised student can imitate it exactly.
defaults:
  # the typed schema (compass_rl/conf/schemas.py): an unknown key or a wrong type is refused
  - /compass_schema/expert@_here_: expert
  - _self_

# expert name (compass_rl.expert.EXPERTS)
name: neighbour
# alignment gain [1/s]
k_align: 1.0
# tracking gain [1/s]
k_track: 1.0
# no cohesion: a centroid pull is not observable from neighbours [m/s^2]
k_cohesion: 0.0
# peak repulsion [m/s^2]
k_repulsion: 6.0
# repulsion range [m] (3.5: the wider lattice re-captures robots the start scattered)
d_repulsion: 3.5
# density of the nominal fleet radius [robots per m^2] (unused without cohesion)
density: 0.25
# cohesion only for robots with a neighbour within this radius [m] (0: all)
cohesion_radius: 0.0
# neighbourhood of the alignment mean [m]: the student's communication radius
local_radius: ${env.r_c}

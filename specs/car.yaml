name: car
description: >
  Kinematic car in the plane (the paper's Example 1): position (y, z), velocity (v_y, v_z) and
  heading as a unit vector (h_y, h_z) = (cos, sin) of the heading angle. Its dynamics are the
  same wherever it is and whichever way it points, so SE(2) acts by rotating position, velocity
  and heading together and translating the position. The controls (acceleration, steering) are
  expressed in the car's own frame, so the group leaves them unchanged.
reference: Sonmez, Junnarkar, Arcak, "Exploiting Symmetry in Dynamics for Model-Based RL with Asymmetric Rewards" (arXiv 2403.19024), Example 1.

state: [y, z, v_y, v_z, h_y, h_z]
control: [acceleration, steering]
constraints:
  - h_y**2 + h_z**2 = 1

group:
  name: SE(2)
  params:
    - {name: ty, kind: real}
    - {name: tz, kind: real}
    - {name: theta, kind: angle}

action:
  state:
    y: cos(theta)*y - sin(theta)*z + ty
    z: sin(theta)*y + cos(theta)*z + tz
    v_y: cos(theta)*v_y - sin(theta)*v_z
    v_z: sin(theta)*v_y + cos(theta)*v_z
    h_y: cos(theta)*h_y - sin(theta)*h_z
    h_z: sin(theta)*h_y + cos(theta)*h_z

cross_section:
  normalize: {y: 0, z: 0, h_y: 1, h_z: 0}

name: goal
description: >
  A fixed goal (a parking spot as highway-env observes it: position (y, z), velocity
  (v_y, v_z), heading (h_y, h_z) = (cos, sin) of its angle). Its dynamics are g' = g, which
  commute with every group action, so any group that acts on the goal's states will do; this
  one keeps the simulator's meaning of each component: SE(2) rotates position, velocity and
  heading together and translates the position (a heading is a unit vector: it rotates, it is
  never translated), and a translation (d_y, d_z) of the velocity, which the simulator holds at
  0 anyway, lets the cross-section remove the velocity too. The cross-section (position 0,
  heading along y, velocity 0) removes the goal from the model's input entirely (rho is empty),
  as in the paper's parking experiment.
reference: Sonmez, Junnarkar, Arcak (arXiv 2403.19024), Section IV-A.

state: [y, z, v_y, v_z, h_y, h_z]
constraints:
  - h_y**2 + h_z**2 = 1
group:
  name: SE(2) x R^2
  params:
    - {name: ty, kind: real}
    - {name: tz, kind: real}
    - {name: theta, kind: angle}
    - {name: dy, kind: real}
    - {name: dz, kind: real}
action:
  state:
    y: cos(theta)*y - sin(theta)*z + ty
    z: sin(theta)*y + cos(theta)*z + tz
    v_y: cos(theta)*v_y - sin(theta)*v_z + dy
    v_z: sin(theta)*v_y + cos(theta)*v_z + dz
    h_y: cos(theta)*h_y - sin(theta)*h_z
    h_z: sin(theta)*h_y + cos(theta)*h_z
cross_section:
  normalize: {y: 0, z: 0, v_y: 0, v_z: 0, h_y: 1, h_z: 0}

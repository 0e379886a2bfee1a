name: planar_quadrotor
description: >
  Planar quadrotor (a drone in the vertical x-z plane): position (x, z), pitch angle theta
  (a plain coordinate), velocities (vx, vz) and pitch rate omega; controls are the two rotor
  thrusts. Its dynamics are the same at every position, so translations of the plane act on
  (x, z). No rotation is declared: gravity points along -z in the world frame, so a rotated
  quadrotor does not follow the rotated trajectory (the dynamics are not SO(2)-invariant), and
  declaring it would make a model wrongly equivariant. rho = (theta, vx, vz, omega).
reference: Standard planar quadrotor model (e.g. Bouadi, Tadjine 2007).

state: [x, z, theta, vx, vz, omega]
control: [thrust_left, thrust_right]
group:
  name: R^2 (translations)
  params:
    - {name: tx, kind: real}
    - {name: tz, kind: real}
action:
  state: {x: x + tx, z: z + tz, theta: theta, vx: vx, vz: vz, omega: omega}
cross_section:
  normalize: {x: 0, z: 0}

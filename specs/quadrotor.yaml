name: quadrotor
description: >
  A quadrotor in space: position (x, y, z) in the world frame (z up), attitude p (a unit
  quaternion, body to world), linear velocity (v_x, v_y, v_z) in the world frame, angular rate
  (omega_x, omega_y, omega_z) in the body frame; the controls are the four rotor thrusts, along
  the body z axis (with the rotor torques they make). Gravity points along -z, so it leaves
  translations in space and rotations about the vertical (yaw) as symmetries, and only those:
  a translation t moves the position, a yaw by alpha rotates the position and the world-frame
  velocity by R_z(alpha) and the attitude by left multiplication with the yaw quaternion
  (cos alpha/2, 0, 0, sin alpha/2); everything body-frame (angular rate, thrusts) is invariant.
  The angle parameter is the half angle beta = alpha/2 (the double cover, as in
  specs/ant.yaml): the quaternion is rotated by (cos beta, sin beta), space by
  cos(2 beta) = cos^2 - sin^2 and sin(2 beta) = 2 sin cos. The cross-section puts the body at
  the origin with no yaw left in its attitude (p_z = 0, p_w > 0): rho is the tilt (p_w, p_x,
  p_y), the velocity in the yaw frame and the body rate.
reference: cartan; the quadrotor model of Mellinger and Kumar, "Minimum snap trajectory generation and control for quadrotors" (ICRA 2011); Sola (2017) for the quaternion conventions.

state:
  - x
  - y
  - z
  - {name: p, kind: quaternion}
  - v_x
  - v_y
  - v_z
  - omega_x
  - omega_y
  - omega_z
control: [f_1, f_2, f_3, f_4]

group:
  name: R^3 x SO(2) (translations and yaw by the half angle beta)
  params:
    - {name: beta, kind: angle}
    - {name: t_x, kind: real}
    - {name: t_y, kind: real}
    - {name: t_z, kind: real}

action:
  state:
    x: (cos(beta)**2 - sin(beta)**2)*x - 2*sin(beta)*cos(beta)*y + t_x
    y: 2*sin(beta)*cos(beta)*x + (cos(beta)**2 - sin(beta)**2)*y + t_y
    z: z + t_z
    p_w: cos(beta)*p_w - sin(beta)*p_z
    p_x: cos(beta)*p_x - sin(beta)*p_y
    p_y: cos(beta)*p_y + sin(beta)*p_x
    p_z: cos(beta)*p_z + sin(beta)*p_w
    v_x: (cos(beta)**2 - sin(beta)**2)*v_x - 2*sin(beta)*cos(beta)*v_y
    v_y: 2*sin(beta)*cos(beta)*v_x + (cos(beta)**2 - sin(beta)**2)*v_y
    v_z: v_z
    omega_x: omega_x
    omega_y: omega_y
    omega_z: omega_z

cross_section:
  normalize: {x: 0, y: 0, z: 0, p_z: 0}
  where: [p_w > 0]

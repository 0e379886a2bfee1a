name: rigid_body
description: >
  A free rigid body: attitude p (a unit quaternion, body to world) and body-frame angular
  velocity (omega_x, omega_y, omega_z), driven by body-frame torques. Rotating the world frame
  (SO(3) as a unit quaternion q) moves the attitude to q * p and leaves body-frame quantities
  unchanged, so Euler's equations commute with it. gamma is the inverse attitude; rho is the
  body angular velocity.
reference: Euler's rigid-body equations; jaxlie / Sola, "A micro Lie theory" for the conventions.
state:
  - {name: p, kind: quaternion}
  - omega_x
  - omega_y
  - omega_z
control: [tau_x, tau_y, tau_z]
group:
  name: SO(3)
  params:
    - {name: q, kind: quaternion}
action:
  state:
    p_w: q_w*p_w - q_x*p_x - q_y*p_y - q_z*p_z
    p_x: q_w*p_x + q_x*p_w + q_y*p_z - q_z*p_y
    p_y: q_w*p_y - q_x*p_z + q_y*p_w + q_z*p_x
    p_z: q_w*p_z + q_x*p_y - q_y*p_x + q_z*p_w
    omega_x: omega_x
    omega_y: omega_y
    omega_z: omega_z
cross_section:
  normalize: {p_w: 1, p_x: 0, p_y: 0, p_z: 0}

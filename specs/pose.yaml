name: pose
description: >
  A rigid body in space, SE(3): attitude p (unit quaternion, body to world), position (x, y, z)
  and body-frame linear and angular velocities, which a change of world frame leaves unchanged.
  The group SE(3) is a unit quaternion q and a translation t acting by p -> q * p and
  position -> R(q) position + t; the cross-section is the identity pose, so gamma is the
  inverse pose (conjugate of p, -R(p)^T position) and rho the body-frame velocities.
reference: cartan; Sola, Deray and Atchuthan, "A micro Lie theory for state estimation in robotics" (2018).
state:
  - {name: p, kind: quaternion}
  - x
  - y
  - z
  - v_x
  - v_y
  - v_z
  - omega_x
  - omega_y
  - omega_z
control: [f_x, f_y, f_z, tau_x, tau_y, tau_z]
group:
  name: SE(3)
  params:
    - {name: q, kind: quaternion}
    - {name: t_x, kind: real}
    - {name: t_y, kind: real}
    - {name: t_z, kind: real}
  law:  # g1 g2 = (q_1 q_2, t_1 + R(q_1) t_2); the quaternion part is built in
    t_x: t_x_1 + (1 - 2*(q_y_1**2 + q_z_1**2))*t_x_2 + 2*(q_x_1*q_y_1 - q_w_1*q_z_1)*t_y_2 + 2*(q_x_1*q_z_1 + q_w_1*q_y_1)*t_z_2
    t_y: t_y_1 + 2*(q_x_1*q_y_1 + q_w_1*q_z_1)*t_x_2 + (1 - 2*(q_x_1**2 + q_z_1**2))*t_y_2 + 2*(q_y_1*q_z_1 - q_w_1*q_x_1)*t_z_2
    t_z: t_z_1 + 2*(q_x_1*q_z_1 - q_w_1*q_y_1)*t_x_2 + 2*(q_y_1*q_z_1 + q_w_1*q_x_1)*t_y_2 + (1 - 2*(q_x_1**2 + q_y_1**2))*t_z_2
action:
  state:
    p_w: q_w*p_w - q_x*p_x - q_y*p_y - q_z*p_z
    p_x: q_w*p_x + q_x*p_w + q_y*p_z - q_z*p_y
    p_y: q_w*p_y - q_x*p_z + q_y*p_w + q_z*p_x
    p_z: q_w*p_z + q_x*p_y - q_y*p_x + q_z*p_w
    x: (1 - 2*(q_y**2 + q_z**2))*x + 2*(q_x*q_y - q_w*q_z)*y + 2*(q_x*q_z + q_w*q_y)*z + t_x
    y: 2*(q_x*q_y + q_w*q_z)*x + (1 - 2*(q_x**2 + q_z**2))*y + 2*(q_y*q_z - q_w*q_x)*z + t_y
    z: 2*(q_x*q_z - q_w*q_y)*x + 2*(q_y*q_z + q_w*q_x)*y + (1 - 2*(q_x**2 + q_y**2))*z + t_z
    v_x: v_x
    v_y: v_y
    v_z: v_z
    omega_x: omega_x
    omega_y: omega_y
    omega_z: omega_z
cross_section:
  normalize: {p_w: 1, p_x: 0, p_y: 0, p_z: 0, x: 0, y: 0, z: 0}

name: two_vectors
description: >
  Two vectors u and v in space (a sun direction and a magnetic field measured in the world
  frame, or any pair of non-parallel vectors) under SO(3), written as a unit quaternion q acting
  on both by the rotation matrix R(q). The cross-section puts u on the positive x axis and v in
  the upper half of the xy plane: gamma(x) is the Gram-Schmidt frame of (u, v), the rotation
  whose rows are u/|u|, the part of v orthogonal to u, normalized, and their cross product; rho
  is (|u|, u.v/|u|, |u x v|/|u|), undefined only where u and v are parallel.
reference: cartan; the Gram-Schmidt (TRIAD) attitude frame of two vector observations (Black, 1964).
state: [u_x, u_y, u_z, v_x, v_y, v_z]
group:
  name: SO(3)
  params:
    - {name: q, kind: quaternion}
action:
  state:
    u_x: (1 - 2*(q_y**2 + q_z**2))*u_x + 2*(q_x*q_y - q_w*q_z)*u_y + 2*(q_x*q_z + q_w*q_y)*u_z
    u_y: 2*(q_x*q_y + q_w*q_z)*u_x + (1 - 2*(q_x**2 + q_z**2))*u_y + 2*(q_y*q_z - q_w*q_x)*u_z
    u_z: 2*(q_x*q_z - q_w*q_y)*u_x + 2*(q_y*q_z + q_w*q_x)*u_y + (1 - 2*(q_x**2 + q_y**2))*u_z
    v_x: (1 - 2*(q_y**2 + q_z**2))*v_x + 2*(q_x*q_y - q_w*q_z)*v_y + 2*(q_x*q_z + q_w*q_y)*v_z
    v_y: 2*(q_x*q_y + q_w*q_z)*v_x + (1 - 2*(q_x**2 + q_z**2))*v_y + 2*(q_y*q_z - q_w*q_x)*v_z
    v_z: 2*(q_x*q_z - q_w*q_y)*v_x + 2*(q_y*q_z + q_w*q_x)*v_y + (1 - 2*(q_x**2 + q_y**2))*v_z
cross_section:
  normalize: {u_y: 0, u_z: 0, v_z: 0}
  where: [u_x > 0, v_y > 0]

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
  rotate:  # R(q) on each vector
    - {by: q, vector: [u_x, u_y, u_z]}
    - {by: q, vector: [v_x, v_y, v_z]}
cross_section:
  normalize: {u_y: 0, u_z: 0, v_z: 0}
  where: [u_x > 0, v_y > 0]

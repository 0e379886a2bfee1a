name: rigid_body_matrix
description: >
  A free rigid body with its attitude as a rotation matrix M (body to world: column j is body
  axis j in world coordinates, M^T M = I, det M = 1, nine states) and its body-frame angular
  velocity, driven by body-frame torques. Rotating the world frame by R(q) moves M to R(q) M
  (each column as a vector) and leaves body-frame quantities unchanged, so Euler's equations and
  M' = M [omega]x commute with it. The cross-section makes R(q) M upper triangular with a positive
  diagonal (M_21 = M_31 = M_32 = 0, M_11 > 0, M_22 > 0): gamma is the Gram-Schmidt frame of M's
  first two columns, which on rotation matrices is M^T (the inverse attitude, as for the
  quaternion attitude of specs/rigid_body.yaml), and stays a rotation for a slightly
  non-orthogonal M (numerical drift). rho is the body angular velocity and the remaining entries
  of R M (1, 0, 0, 1, 0, 1 on rotation matrices).
reference: cartan; Euler's rigid-body equations with the attitude as a direction cosine matrix.
state: [M_11, M_12, M_13, M_21, M_22, M_23, M_31, M_32, M_33, omega_x, omega_y, omega_z]
control: [tau_x, tau_y, tau_z]
constraints:
  - M_11*M_11 + M_21*M_21 + M_31*M_31 - 1
  - M_11*M_12 + M_21*M_22 + M_31*M_32
  - M_11*M_13 + M_21*M_23 + M_31*M_33
  - M_12*M_12 + M_22*M_22 + M_32*M_32 - 1
  - M_12*M_13 + M_22*M_23 + M_32*M_33
  - M_13*M_13 + M_23*M_23 + M_33*M_33 - 1
  - M_11*(M_22*M_33 - M_23*M_32) - M_12*(M_21*M_33 - M_23*M_31) + M_13*(M_21*M_32 - M_22*M_31) - 1
group:
  name: SO(3)
  params:
    - {name: q, kind: quaternion}
action:
  rotate:  # R(q) M: each column of M is a vector in world coordinates
    - {by: q, vector: [M_11, M_21, M_31]}
    - {by: q, vector: [M_12, M_22, M_32]}
    - {by: q, vector: [M_13, M_23, M_33]}
  state:  # body-frame angular velocity: invariant
    omega_x: omega_x
    omega_y: omega_y
    omega_z: omega_z
cross_section:
  normalize: {M_21: 0, M_31: 0, M_32: 0}
  where: [M_11 > 0, M_22 > 0]

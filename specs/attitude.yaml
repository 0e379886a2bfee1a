name: attitude
description: >
  A body's attitude as a unit quaternion p (body to world) under SO(3), written as a unit
  quaternion q acting by left multiplication, p -> q * p (a rotation of the world frame). The
  action on quaternions is free, so the cross-section p = (1, 0, 0, 0) is reached by exactly one
  q: gamma is the inverse attitude, the conjugate (p_w, -p_x, -p_y, -p_z), linear and defined
  everywhere (no sign seam: the sign of q is that of p, see docs/spec.md).
reference: cartan; the quaternion conventions of jaxlie and of Sola, "Quaternion kinematics for the error-state Kalman filter" (2017).
state:
  - {name: p, kind: quaternion}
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
cross_section:
  normalize: {p_w: 1, p_x: 0, p_y: 0, p_z: 0}

name: orbit
description: >
  A spacecraft in a central gravity field (Kepler's problem with thrust): position (x, y, z) and
  velocity (v_x, v_y, v_z) in an inertial frame centred on the planet, thrust (f_x, f_y, f_z) in
  the same frame. Gravity -mu r/|r|^3 commutes with every rotation about the centre, so SO(3)
  (a unit quaternion q acting by R(q) on position, velocity and thrust) is a symmetry of the
  dynamics, while a task (reach an orbit of a given inclination, meet a station) is not. The
  cross-section puts the position on the positive x axis and the velocity in the upper half of
  the xy plane: gamma(x) is the Gram-Schmidt frame of (r, v), the radial-transverse-normal (RTN)
  frame of astrodynamics; rho = (|r|, radial speed r.v/|r|, transverse speed |r x v|/|r|), and
  the canonical control is the thrust's radial, transverse and normal components. Undefined only
  where r and v are parallel (a purely radial trajectory, no orbital plane).
reference: cartan; the RTN (radial, transverse, normal) frame of orbital mechanics, e.g. Vallado, "Fundamentals of Astrodynamics and Applications" (2013).
state: [x, y, z, v_x, v_y, v_z]
control: [f_x, f_y, f_z]
group:
  name: SO(3)
  params:
    - {name: q, kind: quaternion}
action:
  state:
    x: (1 - 2*(q_y**2 + q_z**2))*x + 2*(q_x*q_y - q_w*q_z)*y + 2*(q_x*q_z + q_w*q_y)*z
    y: 2*(q_x*q_y + q_w*q_z)*x + (1 - 2*(q_x**2 + q_z**2))*y + 2*(q_y*q_z - q_w*q_x)*z
    z: 2*(q_x*q_z - q_w*q_y)*x + 2*(q_y*q_z + q_w*q_x)*y + (1 - 2*(q_x**2 + q_y**2))*z
    v_x: (1 - 2*(q_y**2 + q_z**2))*v_x + 2*(q_x*q_y - q_w*q_z)*v_y + 2*(q_x*q_z + q_w*q_y)*v_z
    v_y: 2*(q_x*q_y + q_w*q_z)*v_x + (1 - 2*(q_x**2 + q_z**2))*v_y + 2*(q_y*q_z - q_w*q_x)*v_z
    v_z: 2*(q_x*q_z - q_w*q_y)*v_x + 2*(q_y*q_z + q_w*q_x)*v_y + (1 - 2*(q_x**2 + q_y**2))*v_z
  control:
    f_x: (1 - 2*(q_y**2 + q_z**2))*f_x + 2*(q_x*q_y - q_w*q_z)*f_y + 2*(q_x*q_z + q_w*q_y)*f_z
    f_y: 2*(q_x*q_y + q_w*q_z)*f_x + (1 - 2*(q_x**2 + q_z**2))*f_y + 2*(q_y*q_z - q_w*q_x)*f_z
    f_z: 2*(q_x*q_z - q_w*q_y)*f_x + 2*(q_y*q_z + q_w*q_x)*f_y + (1 - 2*(q_x**2 + q_y**2))*f_z
cross_section:
  normalize: {y: 0, z: 0, v_z: 0}
  where: [x > 0, v_y > 0]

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
  rotate:  # R(q) on each vector: position, velocity, thrust
    - {by: q, vector: [x, y, z]}
    - {by: q, vector: [v_x, v_y, v_z]}
    - {by: q, vector: [f_x, f_y, f_z]}
cross_section:
  normalize: {y: 0, z: 0, v_z: 0}
  where: [x > 0, v_y > 0]

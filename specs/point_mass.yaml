name: point_mass
description: >
  Point mass in the plane pushed by a force (fx, fy): position (x, y), velocity (vx, vy). Its
  dynamics do not depend on where it is, so the translations of the plane act on the position;
  rho is the velocity. (A force fixed in the world frame rules out declaring rotations unless
  the force is rotated too; this spec keeps translations only.)
reference: Textbook double integrator.

state: [x, y, vx, vy]
control: [fx, fy]
group:
  name: R^2 (translations)
  params:
    - {name: tx, kind: real}
    - {name: ty, kind: real}
  law: {tx: tx_1 + tx_2, ty: ty_1 + ty_2}
action:
  state: {x: x + tx, y: y + ty, vx: vx, vy: vy}
cross_section:
  normalize: {x: 0, y: 0}

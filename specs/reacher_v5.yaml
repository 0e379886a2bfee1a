name: reacher_v5
description: >
  The Reacher of specs/reacher.yaml in gymnasium's Reacher-v5 layout (10 dimensions: no
  fingertip z, so no delta_3): x1, x2 = cos of the joint angles, x3, x4 = sines, (x5, x6) =
  target, x7, x8 = joint velocities, (x9, x10) = fingertip minus target. The composition law is
  left for cartan to derive (it finds the same semidirect law as reacher.yaml states).
reference: Sonmez, Junnarkar, Arcak (arXiv 2403.19024), Section IV-B, adapted to Reacher-v5.

state: [x1, x2, x3, x4, x5, x6, x7, x8, x9, x10]
control: [u1, u2]
constraints:
  - x1**2 + x3**2 = 1
  - x2**2 + x4**2 = 1

group:
  name: SO(2) x R^2 (semidirect)
  params:
    - {name: theta, kind: angle}
    - {name: d1, kind: real}
    - {name: d2, kind: real}

action:
  state:
    x1: cos(theta)*x1 - sin(theta)*x3
    x2: x2
    x3: sin(theta)*x1 + cos(theta)*x3
    x4: x4
    x5: cos(theta)*(x5 + d1) - sin(theta)*(x6 + d2)
    x6: sin(theta)*(x5 + d1) + cos(theta)*(x6 + d2)
    x7: x7
    x8: x8
    x9: cos(theta)*(x9 - d1) - sin(theta)*(x10 - d2)
    x10: sin(theta)*(x9 - d1) + cos(theta)*(x10 - d2)

cross_section:
  normalize: {x1: 1, x3: 0, x5: 0, x6: 0}

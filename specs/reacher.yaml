name: reacher
description: >
  Two-link planar arm reaching a target (gymnasium MuJoCo Reacher-v4, the 11-dimensional layout
  the paper uses): x1, x2 = cos of the joint angles, x3, x4 = their sines, (x5, x6) = target
  position, x7, x8 = joint velocities, (x9, x10) = fingertip minus target, x11 = fingertip z
  (always 0). Rotating the first joint and the target together about the base leaves the arm's
  dynamics unchanged, while the target itself does not move; the translation delta of the target
  (and of x11) makes the goal states removable, as in the paper.
reference: Sonmez, Junnarkar, Arcak (arXiv 2403.19024), Section IV-B (Reacher).

state: [x1, x2, x3, x4, x5, x6, x7, x8, x9, x10, x11]
control: [u1, u2]
constraints:
  - x1**2 + x3**2 = 1
  - x2**2 + x4**2 = 1

group:
  name: SO(2) x R^3 (semidirect)
  params:
    - {name: theta, kind: angle}
    - {name: d1, kind: real}
    - {name: d2, kind: real}
    - {name: d3, kind: real}
  # The paper's action is a group action for the semidirect law, not the direct product:
  # (theta1, d1) * (theta2, d2) = (theta1 + theta2, d2 + R(-theta2) d1).
  law:
    theta: theta_1 + theta_2
    d1: d1_2 + cos(theta_2)*d1_1 + sin(theta_2)*d2_1
    d2: d2_2 - sin(theta_2)*d1_1 + cos(theta_2)*d2_1
    d3: d3_1 + d3_2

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
    x11: x11 + d3

cross_section:
  normalize: {x1: 1, x3: 0, x5: 0, x6: 0, x11: 0}

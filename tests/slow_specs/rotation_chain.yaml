name: rotation_chain
description: >
  A chain of four links, each link's direction a unit vector, each joint rotating the links after
  it. It took about a minute to derive (the composition law's angles: every sum of the 8 angle
  symbols tried symbolically); now seconds, checked by tests/test_solver_scale.py. The tests of
  the time budget use the six-link chain (rotation_chain6.yaml) instead.
reference: cartan tests.
state: [c1, s1, c2, s2, c3, s3, c4, s4]
constraints:
  - c1**2 + s1**2 = 1
  - c2**2 + s2**2 = 1
  - c3**2 + s3**2 = 1
  - c4**2 + s4**2 = 1
group:
  params:
    - {name: a1, kind: angle}
    - {name: a2, kind: angle}
    - {name: a3, kind: angle}
    - {name: a4, kind: angle}
action:
  state:
    c1: cos(a1)*c1 - sin(a1)*s1
    s1: sin(a1)*c1 + cos(a1)*s1
    c2: cos(a1 + a2)*c2 - sin(a1 + a2)*s2
    s2: sin(a1 + a2)*c2 + cos(a1 + a2)*s2
    c3: cos(a1 + a2 + a3)*c3 - sin(a1 + a2 + a3)*s3
    s3: sin(a1 + a2 + a3)*c3 + cos(a1 + a2 + a3)*s3
    c4: cos(a1 + a2 + a3 + a4)*c4 - sin(a1 + a2 + a3 + a4)*s4
    s4: sin(a1 + a2 + a3 + a4)*c4 + cos(a1 + a2 + a3 + a4)*s4
cross_section:
  normalize: {c1: 1, s1: 0, c2: 1, s2: 0, c3: 1, s3: 0, c4: 1, s4: 0}

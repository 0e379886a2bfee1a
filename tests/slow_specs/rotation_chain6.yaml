name: rotation_chain6
description: >
  A chain of six links, each link's direction a unit vector, each joint rotating the links after
  it: slow to derive (the law and the inverse are solved over six coupled rotations). Used by
  the tests of the time budget only (the four-link chain, specs of the same kind, now derives
  in seconds).
reference: cartan tests.
state: [c1, s1, c2, s2, c3, s3, c4, s4, c5, s5, c6, s6]
constraints:
  - c1**2 + s1**2 = 1
  - c2**2 + s2**2 = 1
  - c3**2 + s3**2 = 1
  - c4**2 + s4**2 = 1
  - c5**2 + s5**2 = 1
  - c6**2 + s6**2 = 1
group:
  params:
    - {name: a1, kind: angle}
    - {name: a2, kind: angle}
    - {name: a3, kind: angle}
    - {name: a4, kind: angle}
    - {name: a5, kind: angle}
    - {name: a6, kind: angle}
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
    c5: cos(a1 + a2 + a3 + a4 + a5)*c5 - sin(a1 + a2 + a3 + a4 + a5)*s5
    s5: sin(a1 + a2 + a3 + a4 + a5)*c5 + cos(a1 + a2 + a3 + a4 + a5)*s5
    c6: cos(a1 + a2 + a3 + a4 + a5 + a6)*c6 - sin(a1 + a2 + a3 + a4 + a5 + a6)*s6
    s6: sin(a1 + a2 + a3 + a4 + a5 + a6)*c6 + cos(a1 + a2 + a3 + a4 + a5 + a6)*s6
cross_section:
  normalize: {c1: 1, s1: 0, c2: 1, s2: 0, c3: 1, s3: 0, c4: 1, s4: 0, c5: 1, s5: 0, c6: 1, s6: 0}

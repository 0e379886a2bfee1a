name: affine_points
description: >
  Four points in the plane under the affine group of the plane, x -> A x + t with
  A = identity + B invertible (six parameters: B and t). The cross-section moves the first
  three points to (0, 0), (1, 0) and (0, 1), which fixes the group element wherever the three
  points are not collinear (the singular set); rho is the fourth point in the affine frame of
  the first three, its two affine invariants. The action is affine-linear in the state, so the
  composition law, the inverse and the frame are solved by linear elimination.
reference: cartan; a classic moving-frame example (Olver, Classical Invariant Theory).

state: [x1, y1, x2, y2, x3, y3, x4, y4]
group:
  name: Aff(2)
  params:
    - {name: b11, kind: real}
    - {name: b12, kind: real}
    - {name: b21, kind: real}
    - {name: b22, kind: real}
    - {name: t1, kind: real}
    - {name: t2, kind: real}
action:
  state:
    x1: (1 + b11)*x1 + b12*y1 + t1
    y1: b21*x1 + (1 + b22)*y1 + t2
    x2: (1 + b11)*x2 + b12*y2 + t1
    y2: b21*x2 + (1 + b22)*y2 + t2
    x3: (1 + b11)*x3 + b12*y3 + t1
    y3: b21*x3 + (1 + b22)*y3 + t2
    x4: (1 + b11)*x4 + b12*y4 + t1
    y4: b21*x4 + (1 + b22)*y4 + t2
cross_section:
  normalize: {x1: 0, y1: 0, x2: 1, y2: 0, x3: 0, y3: 1}

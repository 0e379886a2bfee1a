name: affine_three_points
description: >
  Three points in the plane under the affine group (x -> A x + t, A = identity + B): a textbook
  group whose closed-form moving frame cartan cannot derive quickly. Used by the tests of the
  time budget only.
reference: cartan tests.
state: [x1, y1, x2, y2, x3, y3]
group:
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
cross_section:
  normalize: {x1: 0, y1: 0, x2: 1, y2: 0, x3: 0, y3: 1}

name: projective_line
description: >
  Four points on the projective line under x -> ((1 + a) x + b)/(c x + 1): a textbook group
  (rho is the cross-ratio) whose law, inverse and frame cartan solves quickly, but whose
  simplification of the closed forms is slow. Used by the tests of the time budget only.
reference: cartan tests.
state: [x1, x2, x3, x4]
group:
  params:
    - {name: a, kind: real}
    - {name: b, kind: real}
    - {name: c, kind: real}
action:
  state:
    x1: ((1 + a)*x1 + b)/(c*x1 + 1)
    x2: ((1 + a)*x2 + b)/(c*x2 + 1)
    x3: ((1 + a)*x3 + b)/(c*x3 + 1)
    x4: ((1 + a)*x4 + b)/(c*x4 + 1)
cross_section:
  normalize: {x1: 0, x2: 1, x3: -1}

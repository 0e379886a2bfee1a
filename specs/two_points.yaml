name: two_points
description: >
  Two points in the plane, (x1, y1) and (x2, y2), under SE(2) acting on both at once (e.g. two
  bodies interacting through a central force). The cross-section moves the first point to the
  origin and the second onto the x axis; the equations then have two solutions (the second
  point on the positive or the negative axis) and the condition x2 > 0 picks one. rho is the
  distance between the points, the only invariant of a pair under rigid motions.
reference: cartan; a classic moving-frame example (Olver, Classical Invariant Theory).

state: [x1, y1, x2, y2]
group:
  name: SE(2)
  params:
    - {name: tx, kind: real}
    - {name: ty, kind: real}
    - {name: theta, kind: angle}
action:
  state:
    x1: cos(theta)*x1 - sin(theta)*y1 + tx
    y1: sin(theta)*x1 + cos(theta)*y1 + ty
    x2: cos(theta)*x2 - sin(theta)*y2 + tx
    y2: sin(theta)*x2 + cos(theta)*y2 + ty
cross_section:
  normalize: {x1: 0, y1: 0, y2: 0}
  where:
    - x2 > 0

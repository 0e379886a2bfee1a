name: linear_scaling
description: >
  A linear system x' = A x + B u (state x1, x2, control u1). Scaling state and control by the
  same positive number lam maps trajectories to trajectories, whatever A and B are, so the
  positive reals act by (x, u) -> (lam x, lam u). The cross-section x1 = 1 is reached only from
  x1 > 0 (a positive scale cannot flip a sign): cartan reports that domain, and x1 = 0 as the
  singular set. rho = x2/x1 and the canonical control is u1/x1.
reference: cartan; homogeneity of linear systems.

state: [x1, x2]
control: [u1]
group:
  name: (R_{>0}, *)
  params:
    - {name: lam, kind: positive}
action:
  state: {x1: lam*x1, x2: lam*x2}
  control: {u1: lam*u1}
cross_section:
  normalize: {x1: 1}

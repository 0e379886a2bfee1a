name: exp_scaling
description: >
  A scalar linear system x' = a x + b u whose dynamics are the same at every scale, with the
  scaling written as exp(s) of a real parameter s (x -> exp(s) x, u -> exp(s) u) rather than as a
  positive parameter. The cross-section x = 1 gives gamma(x) = -log(x) on x > 0; the system
  linear_scaling.yaml is the same with the positive kind.
reference: Scaling symmetry of linear systems; cf. the paper's discussion of scale invariance.

state: [x, v]
control: [u]
group:
  name: (R, +) by exp
  params:
    - {name: s, kind: real}
action:
  state:
    x: exp(s)*x
    v: exp(s)*v
  control:
    u: exp(s)*u
cross_section:
  normalize: {x: 1}

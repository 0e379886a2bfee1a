name: boost
description: >
  Events (t, x) of 1+1 dimensional special relativity (units with c = 1) under Lorentz boosts of
  rapidity b: t -> cosh(b) t + sinh(b) x, x -> sinh(b) t + cosh(b) x, a hyperbolic rotation that
  keeps t**2 - x**2. The cross-section x = 0 (the rest frame of the event) is reached from
  timelike events (|x| < |t|); rho is then t moved there, sign(t) sqrt(t**2 - x**2), the proper
  time. A second event (t2, x2) is boosted alike and its coordinates in that frame are reduced too.
reference: Lorentz boosts as hyperbolic rotations; cf. any special relativity text.

state: [t, x, t2, x2]
group:
  name: SO+(1,1)
  params:
    - {name: b, kind: real}
action:
  state:
    t: cosh(b)*t + sinh(b)*x
    x: sinh(b)*t + cosh(b)*x
    t2: cosh(b)*t2 + sinh(b)*x2
    x2: sinh(b)*t2 + cosh(b)*x2
cross_section:
  normalize: {x: 0}

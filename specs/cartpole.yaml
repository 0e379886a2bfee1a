name: cartpole
description: >
  Cart-pole in gymnasium's CartPole layout: cart position x, cart velocity x_dot, pole angle
  theta (a plain coordinate here, not a group parameter) and pole angular velocity theta_dot,
  pushed by a horizontal force. The dynamics do not depend on where the cart is on its
  (unbounded) track, so the translations of the track act on x alone: the paper's introductory
  example, where exploiting the symmetry means dropping the cart position. rho = (x_dot, theta,
  theta_dot).
reference: Sonmez, Junnarkar, Arcak (arXiv 2403.19024), Introduction; Barto, Sutton, Anderson (1983).

state: [x, x_dot, theta, theta_dot]
control: [force]
group:
  name: R (track translations)
  params:
    - {name: shift, kind: real}
action:
  state: {x: x + shift, x_dot: x_dot, theta: theta, theta_dot: theta_dot}
cross_section:
  normalize: {x: 0}

name: trailer
description: >
  Kinematic car towing a trailer, both headings stored as angles in radians: pose (x, y), car
  heading theta, trailer heading psi; controls are forward speed and steering rate. SE(2) moves
  the pose and turns both headings alike. The cross-section puts the car at the origin heading
  along x, so what is left is the hitch angle psi - theta, read off with atan2 (single-valued in
  (-pi, pi], continuous wherever the hitch angle is not pi).
reference: Standard single-trailer kinematics; cf. the paper's Example 1.

state: [x, y, {name: theta, kind: angle}, {name: psi, kind: angle}]
control: [speed, steer_rate]
group:
  name: SE(2)
  params:
    - {name: tx, kind: real}
    - {name: ty, kind: real}
    - {name: alpha, kind: angle}
action:
  state:
    x: cos(alpha)*x - sin(alpha)*y + tx
    y: sin(alpha)*x + cos(alpha)*y + ty
    theta: theta + alpha
    psi: psi + alpha
cross_section:
  normalize: {x: 0, y: 0, theta: 0}

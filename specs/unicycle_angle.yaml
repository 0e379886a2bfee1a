name: unicycle_angle
description: >
  Unicycle (differential-drive robot) with pose (x, y) and heading theta stored as an angle in
  radians (theta and theta + 2 pi are the same heading); controls are forward speed and turn rate
  in the body frame. SE(2) acts on the pose (the heading turns with the group's rotation) and not
  on the controls. The cross-section puts the robot at the origin heading along x; nothing is
  left to reduce. The same system as unicycle.yaml, whose heading is the unit vector (c, s).
reference: Standard kinematic unicycle; cf. the paper's Example 1 without velocity states.

state: [x, y, {name: theta, kind: angle}]
control: [speed, turn_rate]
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
cross_section:
  normalize: {x: 0, y: 0, theta: 0}

name: unicycle
description: >
  Unicycle (differential-drive robot) with pose (x, y) and heading as a unit vector (c, s) =
  (cos, sin) of the heading angle; controls are forward speed and turn rate in the body frame.
  Its motion is the same anywhere and in any heading, so SE(2) acts on the pose and not on the
  controls. The cross-section puts the robot at the origin heading along x; nothing is left to
  reduce (rho is empty): one step's displacement in the body frame depends on the control only.
reference: Standard kinematic unicycle; cf. the paper's Example 1 without velocity states.

state: [x, y, c, s]
control: [speed, turn_rate]
constraints:
  - c**2 + s**2 = 1
group:
  name: SE(2)
  params:
    - {name: tx, kind: real}
    - {name: ty, kind: real}
    - {name: theta, kind: angle}
action:
  state:
    x: cos(theta)*x - sin(theta)*y + tx
    y: sin(theta)*x + cos(theta)*y + ty
    c: cos(theta)*c - sin(theta)*s
    s: sin(theta)*c + cos(theta)*s
cross_section:
  normalize: {x: 0, y: 0, c: 1, s: 0}

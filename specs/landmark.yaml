name: landmark
description: >
  A pose in the plane that does not move by itself (a parking spot: position (y, z), velocity
  (v_y, v_z) = 0, heading (h_y, h_z)), acted on by SE(2) like the car. Used as a block moved by
  another block's frame in specs/parking_joint.yaml, where the whole scene is rotated and
  translated together so that the goals' positions relative to car 1 are kept.
reference: cartan; the paper's parking scene with one shared SE(2) instead of one per object.

state: [y, z, v_y, v_z, h_y, h_z]
constraints:
  - h_y**2 + h_z**2 = 1
group:
  name: SE(2)
  params:
    - {name: ty, kind: real}
    - {name: tz, kind: real}
    - {name: theta, kind: angle}
action:
  state:
    y: cos(theta)*y - sin(theta)*z + ty
    z: sin(theta)*y + cos(theta)*z + tz
    v_y: cos(theta)*v_y - sin(theta)*v_z
    v_z: sin(theta)*v_y + cos(theta)*v_z
    h_y: cos(theta)*h_y - sin(theta)*h_z
    h_z: sin(theta)*h_y + cos(theta)*h_z
cross_section:
  normalize: {y: 0, z: 0, h_y: 1, h_z: 0}

name: parking_joint
description: >
  The two-car parking scene of specs/parking.yaml with a single SE(2) moving the whole scene
  (both cars and both goals rotated and translated together) instead of one group per object.
  This keeps what the per-object frames throw away: where car 2 and the goals are relative to
  car 1. The cross-section puts car 1 at the origin heading along y; rho is the rest of the
  scene in car 1's frame (24 - 4 = 20 components: car 1's 4 normalized components are fixed,
  three by the group and one by its heading constraint).
reference: cartan, beyond the paper.
blocks:
  - {name: car1, spec: car.yaml}
  - {name: car2, spec: car.yaml, group: car1}
  - {name: goal1, spec: landmark.yaml, group: car1}
  - {name: goal2, spec: landmark.yaml, group: car1}

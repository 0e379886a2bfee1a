name: parking
description: >
  highway-env parking-v0 with two controlled cars, as in the paper: the 24-dimensional state is
  car 1, car 2, goal 1, goal 2 (each y, z, v_y, v_z, h_y, h_z as KinematicsGoal observes x, y,
  vx, vy, cos_h, sin_h), the control is each car's (acceleration, steering). Each car gets its
  own SE(2) (Example 1) and each goal its own translation group, so rho keeps each car's
  velocity in its own frame: 24 -> 4.
reference: Sonmez, Junnarkar, Arcak (arXiv 2403.19024), Section IV-A.
blocks:
  - {name: car1, spec: car.yaml}
  - {name: car2, spec: car.yaml}
  - {name: goal1, spec: goal.yaml}
  - {name: goal2, spec: goal.yaml}

name: ant
description: >
  gymnasium MuJoCo Ant-v5 made with exclude_current_positions_from_observation=False and
  include_cfrc_ext_in_observation=False: the 29-number observation is qpos (torso x, y, z, the
  torso quaternion qw, qx, qy, qz, then the 8 hinge angles) followed by qvel (torso linear
  velocity in the world frame, torso angular velocity in the body frame, 8 hinge velocities);
  the control is the 8 hinge torques. The floor is flat and unbounded, so a translation in the
  plane and a rotation by alpha about the vertical commute with the simulator's step:
  (x, y) -> R(alpha) (x, y) + t, q -> q_yaw(alpha) * q with q_yaw = (cos alpha/2, 0, 0,
  sin alpha/2), (vx, vy) -> R(alpha) (vx, vy), everything else unchanged. The angle parameter
  here is beta = alpha/2 (the double cover): the quaternion is rotated by (cos beta, sin beta),
  the plane by cos(2 beta) = cos^2 - sin^2 and sin(2 beta) = 2 sin cos. The reward (progress
  along world x) is not symmetric; it is left to the task.
reference: gymnasium MuJoCo Ant-v5; Schulman et al. (2016), High-dimensional continuous control using generalized advantage estimation.

state: [x, y, z, qw, qx, qy, qz, hip_1, ankle_1, hip_2, ankle_2, hip_3, ankle_3, hip_4, ankle_4,
        vx, vy, vz, wx, wy, wz, v_hip_1, v_ankle_1, v_hip_2, v_ankle_2, v_hip_3, v_ankle_3,
        v_hip_4, v_ankle_4]
control: [tau_hip_4, tau_ankle_4, tau_hip_1, tau_ankle_1, tau_hip_2, tau_ankle_2, tau_hip_3,
          tau_ankle_3]

group:
  name: SE(2) on the floor, yaw by the half angle beta
  params:
    - {name: beta, kind: angle}
    - {name: tx, kind: real}
    - {name: ty, kind: real}

action:
  state:
    x: (cos(beta)**2 - sin(beta)**2)*x - 2*sin(beta)*cos(beta)*y + tx
    y: 2*sin(beta)*cos(beta)*x + (cos(beta)**2 - sin(beta)**2)*y + ty
    z: z
    qw: cos(beta)*qw - sin(beta)*qz
    qx: cos(beta)*qx - sin(beta)*qy
    qy: cos(beta)*qy + sin(beta)*qx
    qz: cos(beta)*qz + sin(beta)*qw
    hip_1: hip_1
    ankle_1: ankle_1
    hip_2: hip_2
    ankle_2: ankle_2
    hip_3: hip_3
    ankle_3: ankle_3
    hip_4: hip_4
    ankle_4: ankle_4
    vx: (cos(beta)**2 - sin(beta)**2)*vx - 2*sin(beta)*cos(beta)*vy
    vy: 2*sin(beta)*cos(beta)*vx + (cos(beta)**2 - sin(beta)**2)*vy
    vz: vz
    wx: wx
    wy: wy
    wz: wz
    v_hip_1: v_hip_1
    v_ankle_1: v_ankle_1
    v_hip_2: v_hip_2
    v_ankle_2: v_ankle_2
    v_hip_3: v_hip_3
    v_ankle_3: v_ankle_3
    v_hip_4: v_hip_4
    v_ankle_4: v_ankle_4

cross_section:
  normalize: {x: 0, y: 0, qz: 0}
  where: [qw > 0]

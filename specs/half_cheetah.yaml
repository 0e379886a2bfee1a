name: half_cheetah
description: >
  gymnasium MuJoCo HalfCheetah-v5 made with exclude_current_positions_from_observation=False:
  the 18-number observation is qpos (rootx, rootz, rooty, then the back and front thigh, shin
  and foot angles) followed by qvel in the same order; the control is the six joint torques.
  The floor is flat and unbounded along x, so the dynamics do not depend on where the cheetah
  is: translating rootx by t commutes with the simulator's step (checked with
  env.unwrapped.set_state, to 5e-13 over random states and 5 steps). Height (rootz) is not a
  symmetry: gravity and the floor break it. The reward (forward velocity) is left to the task.
reference: gymnasium MuJoCo HalfCheetah-v5; Wawrzynski (2009), A cat-like robot real-time learning to run.

state: [rootx, rootz, rooty, bthigh, bshin, bfoot, fthigh, fshin, ffoot,
        v_rootx, v_rootz, v_rooty, v_bthigh, v_bshin, v_bfoot, v_fthigh, v_fshin, v_ffoot]
control: [tau_bthigh, tau_bshin, tau_bfoot, tau_fthigh, tau_fshin, tau_ffoot]

group:
  name: R (translation along x)
  params:
    - {name: t, kind: real}
  law: {t: t_1 + t_2}

action:
  state:
    rootx: rootx + t
    rootz: rootz
    rooty: rooty
    bthigh: bthigh
    bshin: bshin
    bfoot: bfoot
    fthigh: fthigh
    fshin: fshin
    ffoot: ffoot
    v_rootx: v_rootx
    v_rootz: v_rootz
    v_rooty: v_rooty
    v_bthigh: v_bthigh
    v_bshin: v_bshin
    v_bfoot: v_bfoot
    v_fthigh: v_fthigh
    v_fshin: v_fshin
    v_ffoot: v_ffoot

cross_section:
  normalize: {rootx: 0}

name: goal
description: >
  A fixed goal (a parking spot as highway-env observes it: y, z, v_y, v_z, h_y, h_z). Its
  dynamics are g' = g, which commute with every translation of R^6, so the group (R^6, +) acts
  by g + delta and the cross-section g = 0 removes the goal from the model's input entirely
  (rho is empty), as in the paper's parking experiment.
reference: Sonmez, Junnarkar, Arcak (arXiv 2403.19024), Section IV-A.

state: [y, z, v_y, v_z, h_y, h_z]
group:
  name: (R^6, +)
  params:
    - {name: d1, kind: real}
    - {name: d2, kind: real}
    - {name: d3, kind: real}
    - {name: d4, kind: real}
    - {name: d5, kind: real}
    - {name: d6, kind: real}
  law: {d1: d1_1 + d1_2, d2: d2_1 + d2_2, d3: d3_1 + d3_2, d4: d4_1 + d4_2, d5: d5_1 + d5_2, d6: d6_1 + d6_2}
action:
  state: {y: y + d1, z: z + d2, v_y: v_y + d3, v_z: v_z + d4, h_y: h_y + d5, h_z: h_z + d6}
cross_section:
  normalize: {y: 0, z: 0, v_y: 0, v_z: 0, h_y: 0, h_z: 0}

# Pan et al. 2018, section 4.3: Case 2, noise variance R = 8, eq. (34).
# Tables 1 and 2, section 4.2. Keys left out take their documented defaults
# (`qbot config-keys` lists them all).
name: paper_case2
description: "Simulation study, Case 2 (R = 8): 3 robots, 30 m x 30 m, source at [15, 15], 20 s at 1 ms"
source: [15.0, 15.0]
sim:
  dt: 0.001
  duration: 20.0
  seed: 1
arena: {x_min: 0.0, x_max: 30.0, y_min: 0.0, y_max: 30.0}
field:
  noise_variance: 8.0          # sqrt(8) x rand of (34)
particle_filter:
  particles: 10000
  noise_variance: 8.0          # R of (11), (12)
consensus: {alpha: 17.0, beta: 22.0}
trigger:
  gamma: 0.1
  rule: dynamic
leader:
  step: 0.001                  # lambda
  offset: [0.3333333333333333, 0.3333333333333333]   # d_0
radio:
  range: 5.0
# Initial hand positions are not given in the paper: the team starts in formation near a
# corner of the arena, about 17 m from the source. Offsets d are section 4.2's.
robots:
  - {id: 1, position: [3.0, 3.0], velocity: [0.1, 0.1], offset: [0.0, 0.0]}
  - {id: 2, position: [4.0, 3.0], velocity: [0.1, 0.1], offset: [1.0, 0.0]}
  - {id: 3, position: [3.0, 4.0], velocity: [0.1, 0.1], offset: [0.0, 1.0]}
paper_table_name: "Table 4"
paper_table:
  - {id: 1, fre_mean: 1.37, fre_std: 0.54, le_mean: 1.07, le_std: 0.44}
  - {id: 2, fre_mean: 8.55, fre_std: 0.50, le_mean: 1.69, le_std: 1.08}
  - {id: 3, fre_mean: 8.07, fre_std: 0.59, le_mean: 0.70, le_std: 0.71}

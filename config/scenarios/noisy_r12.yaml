# Case 1's team with R = 12 (field and filter).
name: noisy_r12
source: [15.0, 15.0]
sim: {dt: 0.001, duration: 20.0, seed: 1}
arena: {x_min: 0.0, x_max: 30.0, y_min: 0.0, y_max: 30.0}
particle_filter: {particles: 10000, noise_variance: 12.0}
field: {noise_variance: 12.0}
consensus: {alpha: 17.0, beta: 22.0}
trigger: {gamma: 0.1, rule: dynamic}
leader: {step: 0.001, offset: [0.3333333333333333, 0.3333333333333333]}
radio: {range: 5.0}
robots:
  - {id: 1, position: [3.0, 3.0], velocity: [0.1, 0.1], offset: [0.0, 0.0]}
  - {id: 2, position: [4.0, 3.0], velocity: [0.1, 0.1], offset: [1.0, 0.0]}
  - {id: 3, position: [3.0, 4.0], velocity: [0.1, 0.1], offset: [0.0, 1.0]}

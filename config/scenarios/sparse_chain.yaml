# Five robots in a chain 1 m apart with a 1.5 m radio range: each hears only its neighbours (a sparse graph).
name: sparse_chain
source: [20.0, 12.0]
sim: {dt: 0.001, duration: 20.0, seed: 1}
arena: {x_min: 0.0, x_max: 30.0, y_min: 0.0, y_max: 30.0}
particle_filter: {particles: 10000, noise_variance: 5.0}
field: {noise_variance: 5.0}
consensus: {alpha: 17.0, beta: 22.0}
trigger: {gamma: 0.1, rule: dynamic}
leader: {step: 0.001, offset: [2.0, 0.0]}
radio: {range: 1.5}
robots:
  - {id: 1, position: [3.0, 3.0], velocity: [0.1, 0.1], offset: [0.0, 0.0]}
  - {id: 2, position: [4.0, 3.0], velocity: [0.1, 0.1], offset: [1.0, 0.0]}
  - {id: 3, position: [5.0, 3.0], velocity: [0.1, 0.1], offset: [2.0, 0.0]}
  - {id: 4, position: [6.0, 3.0], velocity: [0.1, 0.1], offset: [3.0, 0.0]}
  - {id: 5, position: [7.0, 3.0], velocity: [0.1, 0.1], offset: [4.0, 0.0]}

# Ten robots in two rows, everyone within range of everyone at the start.
name: ten_robots
source: [20.0, 18.0]
sim: {dt: 0.001, duration: 20.0, seed: 1}
arena: {x_min: 0.0, x_max: 30.0, y_min: 0.0, y_max: 30.0}
particle_filter: {particles: 10000, noise_variance: 5.0}
field: {noise_variance: 5.0}
consensus: {alpha: 17.0, beta: 22.0}
trigger: {gamma: 0.1, rule: dynamic}
leader: {step: 0.001, offset: [2.0, 0.5]}
radio: {range: 5.0}
robots:
  - {id: 1, position: [3.0, 3.0], velocity: [0.1, 0.1], offset: [0.0, 0.0]}
  - {id: 2, position: [4.0, 3.0], velocity: [0.1, 0.1], offset: [1.0, 0.0]}
  - {id: 3, position: [5.0, 3.0], velocity: [0.1, 0.1], offset: [2.0, 0.0]}
  - {id: 4, position: [6.0, 3.0], velocity: [0.1, 0.1], offset: [3.0, 0.0]}
  - {id: 5, position: [7.0, 3.0], velocity: [0.1, 0.1], offset: [4.0, 0.0]}
  - {id: 6, position: [3.0, 4.0], velocity: [0.1, 0.1], offset: [0.0, 1.0]}
  - {id: 7, position: [4.0, 4.0], velocity: [0.1, 0.1], offset: [1.0, 1.0]}
  - {id: 8, position: [5.0, 4.0], velocity: [0.1, 0.1], offset: [2.0, 1.0]}
  - {id: 9, position: [6.0, 4.0], velocity: [0.1, 0.1], offset: [3.0, 1.0]}
  - {id: 10, position: [7.0, 4.0], velocity: [0.1, 0.1], offset: [4.0, 1.0]}

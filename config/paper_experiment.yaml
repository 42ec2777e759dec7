# Pan et al. 2018, section 5: three Qbots in the lab, OptiTrack poses, Zigbee radios.
# The particle filter predicts with the noise-free model (38); the simulated signal module
# adds the uniform noise term of (33). Table 5 gives the robots; Table 2 the algorithm.
# The paper gives neither the lab's size nor the source's position: this is a 4 m x 4 m
# tracked area with the source at [3, 3] and the team starting in the opposite corner.
name: paper_experiment
description: "Experiment (section 5): 3 Qbots, eq. (38), OptiTrack at 120 Hz, lossy Zigbee, 20 s at 1 ms"
source: [3.0, 3.0]
sim: {dt: 0.001, duration: 20.0, seed: 1}
arena: {x_min: 0.0, x_max: 4.0, y_min: 0.0, y_max: 4.0}
field:
  noise_variance: 5.0          # the module's readings are noisy; (38) itself has no noise term
robot_model:                   # Table 5
  mass: 2.92
  hand_offset: 0.126
  inertia: 0.05
  wheel_radius: 0.03
  axle_length: 0.252
  wheel_inertia: 0.002
  v_max: 0.7                   # the Qbot 2 base tops out at 0.7 m/s
  omega_max: 3.14
particle_filter:
  particles: 10000
  noise_variance: 5.0
consensus: {alpha: 17.0, beta: 22.0}
trigger: {gamma: 0.1, rule: dynamic, heartbeat: 0.5}
leader:
  step: 0.001
  v_max: 0.3
  offset: [0.16666666666666666, 0.16666666666666666]
radio: {range: 5.0, loss: 0.02, latency: 0.01, neighbour_timeout: 1.5}
mocap: {rate: 120.0, noise_position: 0.0005, noise_yaw: 0.002, latency: 0.005, drop_probability: 0.01}
sensor: {rate: 1000.0}
estimator: {mode: kalman}
robots:
  - {id: 1, position: [0.6, 0.6], velocity: [0.1, 0.1], offset: [0.0, 0.0]}
  - {id: 2, position: [1.1, 0.6], velocity: [0.1, 0.1], offset: [0.5, 0.0]}
  - {id: 3, position: [0.6, 1.1], velocity: [0.1, 0.1], offset: [0.0, 0.5]}
paper_table_name: "Table 6"
paper_table:
  - {id: 1, fre_mean: 6.21, fre_std: 0.34, le_mean: 0.30, le_std: 0.08}
  - {id: 2, fre_mean: 12.56, fre_std: 1.05, le_mean: 0.46, le_std: 0.17}
  - {id: 3, fre_mean: 11.64, fre_std: 1.23, le_mean: 0.27, le_std: 0.07}

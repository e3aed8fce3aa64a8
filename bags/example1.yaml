# Example 1 of Ford (DSTO-TR-0764): the scalar plant A = B = C = D = 1, x_0 = 0, observed by a
# Kalman filter and the risk-sensitive filter (θ = 0.5, Q = 1) that both assume A = 0.9,
# D = 1.2 (Table 1, row Â = 0.9). 1000 samples at 100 Hz.
gauss_markov_simulator:
  ros__parameters:
    model.dt: 0.01
    model.A: [1.0]
    model.B: [1.0]
    model.C: [1.0]
    model.D: [1.0]
    model.state_names: [x]
    simulator.seed: 1
    simulator.rate: 100.0
    simulator.steps: 1000
    simulator.start_time: 100.0
    simulator.frame_id: map
    simulator.measurement.topic: /measurement
    simulator.measurement.type: geometry_msgs/msg/Vector3Stamped
    simulator.measurement.fields: [vector.x]
    simulator.ground_truth.topic: /ground_truth

rs_estimator:
  ros__parameters:
    model.dt: 0.01
    model.A: [0.9]
    model.B: [1.0]
    model.C: [1.0]
    model.D: [1.2]
    model.state_names: [x]
    filter.mode: rs
    filter.theta: 0.5
    filter.Q: [1.0]
    filter.P0: [1.0]
    measurements.names: [sensor]
    measurements.sensor.topic: /measurement
    measurements.sensor.type: geometry_msgs/msg/Vector3Stamped
    measurements.sensor.fields: [vector.x]
    measurements.sensor.qos: reliable
    measurements.sensor.depth: 1000
    output.frame_id: map

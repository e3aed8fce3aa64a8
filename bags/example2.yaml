# Example 2 of Ford: x_k+1 = 0.9 x_k + 0.1 w_k+1, y_k = x_k + 0.1 v_k, x_0 = 0. The estimator
# assumes the wrong C = 0.6 (B = D = 0.1) and estimates A online from Â_0 = 0.6 with the
# risk-sensitive filter's states (3.6), θ = 35, Q = 1 (admissible: θ < C²/DD' = 36).
gauss_markov_simulator:
  ros__parameters:
    model.dt: 0.01
    model.A: [0.9]
    model.B: [0.1]
    model.C: [1.0]
    model.D: [0.1]
    model.state_names: [x]
    simulator.seed: 2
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
    model.A: [0.6]
    model.B: [0.1]
    model.C: [0.6]
    model.D: [0.1]
    model.state_names: [x]
    filter.mode: rs
    filter.theta: 35.0
    filter.Q: [1.0]
    filter.P0: [0.01]
    measurements.names: [sensor]
    measurements.sensor.topic: /measurement
    measurements.sensor.type: geometry_msgs/msg/Vector3Stamped
    measurements.sensor.fields: [vector.x]
    measurements.sensor.qos: reliable
    measurements.sensor.depth: 1000
    adaptation.enabled: true
    adaptation.driver: rs
    adaptation.estimate: A
    adaptation.warmup: 10
    output.frame_id: map

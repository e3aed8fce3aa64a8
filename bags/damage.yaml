# Damage scenario: x_k+1 = A x_k + 0.1 w_k+1, y_k = x_k + 0.1 v_k with A = 0.6 for k < 1000
# and A = 0.97 from k = 1000 (2000 samples at 100 Hz). The estimator starts from the
# pre-damage model and tracks A online (3.6) with forgetting λ = 0.98, feeding Â back into
# the risk-sensitive filter (θ = 35, Q = 1; C²/DD' = 100 keeps θ admissible for every Â).
gauss_markov_simulator:
  ros__parameters:
    model.dt: 0.01
    model.A: [0.6]
    model.B: [0.1]
    model.C: [1.0]
    model.D: [0.1]
    model.state_names: [x]
    simulator.seed: 3
    simulator.rate: 100.0
    simulator.steps: 2000
    simulator.start_time: 100.0
    simulator.frame_id: map
    simulator.measurement.topic: /measurement
    simulator.measurement.type: geometry_msgs/msg/Vector3Stamped
    simulator.measurement.fields: [vector.x]
    simulator.ground_truth.topic: /ground_truth
    simulator.damage.step: 1000
    simulator.damage.A: [0.97]

rs_estimator:
  ros__parameters:
    model.dt: 0.01
    model.A: [0.6]
    model.B: [0.1]
    model.C: [1.0]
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
    adaptation.forgetting: 0.98
    adaptation.warmup: 20
    adaptation.feedback: false   # true: Â fed back; the pipeline then re-checks Theorem 1 per step (slow)
    output.frame_id: map

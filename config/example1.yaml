# Example 1 of the paper (Section 2.2): true plant A = B = C = D = 1, x0 = 0; the filters
# assume A = 0.9, D = 1.2 (model error). Risk-sensitive filter θ = 0.5, Q = 1.
# Sensor: geometry_msgs/PointStamped (point.x). Switch to the Kalman filter at run time with
#   filter.mode: kf   (a parameter set; the state carries over).
gauss_markov_simulator:
  ros__parameters:
    model.dt: 0.02
    model.A: [1.0]
    model.B: [1.0]
    model.C: [1.0]
    model.D: [1.0]
    simulator.seed: 1
    simulator.rate: 50.0
    simulator.measurement.topic: /example1/y
    simulator.measurement.type: geometry_msgs/msg/PointStamped
    simulator.measurement.fields: [point.x]
    simulator.ground_truth.topic: /example1/ground_truth

rs_estimator:
  ros__parameters:
    model.dt: 0.02
    model.A: [0.9]
    model.B: [1.0]
    model.C: [1.0]
    model.D: [1.2]
    filter.mode: rs
    filter.theta: 0.5
    filter.Q: [1.0]
    measurements.names: [sensor]
    measurements.sensor.topic: /example1/y
    measurements.sensor.type: geometry_msgs/msg/PointStamped
    measurements.sensor.fields: [point.x]

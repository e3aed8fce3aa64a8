# Example 2 of the paper (Section 3.3.1): true plant A = 0.9, C = 1, B = D = 0.1, x0 = 0.
# Assumed model B = 0.1, C = 0.6, D = 0.1 (not the true one) and initial guess A0 = 0.6;
# the online risk-sensitive adaptive estimator (3.6) with θ = 35, Q = 1 estimates A and
# publishes Â on ~/model. θ = 35 sits just under the existence bound C²/DD' = 36 (+ prior).
# Sensor: std_msgs/Float64MultiArray data[0:1] (no header: stamped with the receive time).
gauss_markov_simulator:
  ros__parameters:
    model.dt: 0.01
    model.A: [0.9]
    model.B: [0.1]
    model.C: [1.0]
    model.D: [0.1]
    simulator.seed: 2
    simulator.rate: 100.0
    simulator.measurement.topic: /example2/y
    simulator.measurement.type: std_msgs/msg/Float64MultiArray
    simulator.measurement.fields: [data]
    simulator.measurement.qos: reliable
    simulator.ground_truth.topic: /example2/ground_truth

rs_estimator:
  ros__parameters:
    model.dt: 0.01
    model.A: [0.6]
    model.B: [0.1]
    model.C: [0.6]
    model.D: [0.1]
    filter.mode: rs
    filter.theta: 35.0
    filter.Q: [1.0]
    filter.P0: [0.01]
    measurements.names: [sensor]
    measurements.sensor.topic: /example2/y
    measurements.sensor.type: std_msgs/msg/Float64MultiArray
    measurements.sensor.fields: ['data[0:1]']
    measurements.sensor.qos: reliable
    time.use_header_stamp: false
    adaptation.enabled: true
    adaptation.driver: rs
    adaptation.estimate: A
    adaptation.statistics: plugin
    adaptation.warmup: 20
    adaptation.feedback: true

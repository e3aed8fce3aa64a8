# A damage scenario: the plant's A drops from 0.95 to 0.7 at sample 1000 (10 s at 100 Hz),
# as a damaged airframe's dynamics change. The estimator tracks it with the online
# risk-sensitive adaptive estimator (forgetting λ = 0.99, about 100 samples of memory) and
# feeds Â back into its filter; the windowed NIS test reports the inconsistency meanwhile.
# Sensor: sensor_msgs/Imu linear_acceleration.x (an accelerometer-like channel).
gauss_markov_simulator:
  ros__parameters:
    model.dt: 0.01
    model.A: [0.95]
    model.B: [0.3]
    model.C: [1.0]
    model.D: [0.2]
    simulator.seed: 3
    simulator.rate: 100.0
    simulator.damage.step: 1000
    simulator.damage.A: [0.7]
    simulator.measurement.topic: /damage/imu
    simulator.measurement.type: sensor_msgs/msg/Imu
    simulator.measurement.fields: [linear_acceleration.x]
    simulator.ground_truth.topic: /damage/ground_truth

rs_estimator:
  ros__parameters:
    model.dt: 0.01
    model.A: [0.95]
    model.B: [0.3]
    model.C: [1.0]
    model.D: [0.2]
    filter.mode: rs
    filter.theta: 2.0
    filter.Q: [1.0]
    measurements.names: [imu]
    measurements.imu.topic: /damage/imu
    measurements.imu.type: sensor_msgs/msg/Imu
    measurements.imu.fields: [linear_acceleration.x]
    adaptation.enabled: true
    adaptation.driver: rs
    adaptation.estimate: A
    adaptation.forgetting: 0.99
    adaptation.warmup: 50
    adaptation.feedback: true
    consistency.window: 100
    consistency.action: none

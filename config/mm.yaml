# The damage scenario (config/damage.yaml's plant: A drops from 0.95 to 0.7 at sample 1000)
# tracked by the Bayesian multiple-model filter instead of adaptation: a bank of two Kalman
# filters, the nominal model (model.*) and the damaged one (mm.models.damaged.A over it),
# mixed as an IMM with a switching probability of 1/2000 per step into the damaged model
# (and none back). ~/state is the probability-weighted estimate; ~/model adds
# probability[nominal] and probability[damaged]. filter.mode can be switched between kf, rs
# and mm at run time (ros2 param set /rs_estimator filter.mode kf).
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
    simulator.measurement.topic: /mm/imu
    simulator.measurement.type: sensor_msgs/msg/Imu
    simulator.measurement.fields: [linear_acceleration.x]
    simulator.ground_truth.topic: /mm/ground_truth

rs_estimator:
  ros__parameters:
    model.dt: 0.01
    model.A: [0.95]
    model.B: [0.3]
    model.C: [1.0]
    model.D: [0.2]
    filter.mode: mm
    filter.theta: 2.0
    filter.Q: [1.0]
    mm.models.names: [nominal, damaged]
    mm.models.damaged.A: [0.7]
    mm.prior: [0.99, 0.01]
    mm.switching: [0.9995, 0.0005, 0.0, 1.0]
    measurements.names: [imu]
    measurements.imu.topic: /mm/imu
    measurements.imu.type: sensor_msgs/msg/Imu
    measurements.imu.fields: [linear_acceleration.x]

# The demo graph (rs-demo, make demo): a guidance-like tracking model at 100 Hz.
# States: position [m], velocity [m/s]; known input: the commanded acceleration [m/s^2];
# sensors (geometry_msgs/Vector3Stamped, vector.x): a position fix every step with 0.5 m
# noise and a velocity sensor every 10th step with 1 m/s noise, delivered 20-50 ms late
# (after later position fixes: the estimator re-filters); each loses 10 % of its samples.
# x[k+1] = A x[k] + G u[k] + B w[k+1],  y[k] = C x[k] + D v[k]   (eq. 2.1, dt = 0.01 s).
# Matrices are flat row-major lists (ROS parameters cannot nest lists); write every number
# as a float (1.0, not 1): ROS parameters are strictly typed.
#
# Model error the estimator does not know about: the simulated airframe responds to the
# command with 80% of the nominal gain, its velocity decays slightly, and gusts make its
# acceleration noise four times the nominal one. The estimator assumes the nominal model.
# Over 20 seeds x 2000 samples (the pipeline fed the simulator's sensor schedule, scored as
# rs-demo scores: every estimate against the truth at its stamp) the measured cost (2.7) of
# the RS filter at θ = 2 is about 7% below the Kalman filter's (0.969 vs 1.041, lower in
# 20 of 20 seeds): the situation of Example 1 of the paper, in a guidance-like model.
# The adaptive estimate Â stays at the nominal A here: the A regression takes pairs of
# consecutive complete steps (README: Adaptation, partial steps), and with a sensor at 1 in
# 10 no step pair is complete.
gauss_markov_simulator:
  ros__parameters:
    model.dt: 0.01
    model.A: [1.0, 0.01, 0.0, 0.995]
    model.B: [0.0005, 0.0, 0.0, 0.2]
    model.C: [1.0, 0.0, 0.0, 1.0]
    model.D: [0.5, 0.0, 0.0, 1.0]
    model.G: [0.00004, 0.008]
    model.state_names: [position, velocity]
    model.state_units: [m, m/s]
    simulator.seed: 1
    simulator.rate: 100.0
    # two sensors of y = (position, velocity): a position fix every step and a velocity
    # sensor (e.g. a Doppler radar) every 10th, 20 ms late with up to 30 ms of delivery
    # jitter, so it arrives after later position fixes; each loses 10 % of its samples
    simulator.sensors.names: [position, velocity]
    simulator.sensors.position.rows: [0, 1]
    simulator.sensors.position.topic: /target/position
    simulator.sensors.position.drop_probability: 0.1
    simulator.sensors.velocity.rows: [1, 2]
    simulator.sensors.velocity.topic: /target/velocity
    simulator.sensors.velocity.divisor: 10
    simulator.sensors.velocity.latency: 0.02
    simulator.sensors.velocity.jitter: 0.03
    simulator.sensors.velocity.drop_probability: 0.1
    simulator.ground_truth.topic: /target/ground_truth
    simulator.control.topic: /target/accel_cmd
    simulator.control.type: geometry_msgs/msg/Vector3Stamped
    simulator.control.fields: [vector.x]
    simulator.control.profile: sine
    simulator.control.amplitude: 2.0
    simulator.control.period: 4.0

rs_estimator:
  ros__parameters:
    model.dt: 0.01
    model.A: [1.0, 0.01, 0.0, 1.0]
    model.B: [0.0005, 0.0, 0.0, 0.05]
    model.C: [1.0, 0.0, 0.0, 1.0]
    model.D: [0.5, 0.0, 0.0, 1.0]
    model.G: [0.00005, 0.01]
    model.state_names: [position, velocity]
    model.state_units: [m, m/s]
    filter.mode: rs
    filter.theta: 2.0
    filter.Q: [1.0, 0.0, 0.0, 0.01]       # risk on the position error; bound θ < 3.35
    #                                       (position alone; 4.0 with both sensors)
    filter.P0: [1.0, 0.0, 0.0, 1.0]
    measurements.names: [position, velocity]
    measurements.position.topic: /target/position
    measurements.position.type: geometry_msgs/msg/Vector3Stamped
    measurements.position.fields: [vector.x]
    measurements.position.qos: sensor_data
    # best effort keeps only the newest `depth` samples: 100 (1 s) rides out a stall of this
    # node or a catch-up burst of the simulator on a loaded machine; at the default 10 a
    # stall lost runs of > 20 samples, and θ = 2 fails Theorem 1 after 20 predict-only steps
    # (the last-resort clamp then lowers θ until the covariance has shrunk back)
    measurements.position.depth: 100
    measurements.velocity.topic: /target/velocity
    measurements.velocity.type: geometry_msgs/msg/Vector3Stamped
    measurements.velocity.fields: [vector.x]
    measurements.velocity.qos: sensor_data
    measurements.velocity.depth: 10
    measurements.velocity.divisor: 10        # counts its missed steps against 1 in 10
    measurements.velocity.timeout: 0.5
    measurements.position.timeout: 0.1
    control.topic: /target/accel_cmd
    control.type: geometry_msgs/msg/Vector3Stamped
    control.fields: [vector.x]
    control.timeout: 0.1
    adaptation.enabled: true
    adaptation.driver: rs
    adaptation.estimate: A
    adaptation.forgetting: 0.999
    adaptation.warmup: 50
    output.frame_id: map
    # The standard messages and plot channels (README: Typed outputs; layouts/ for
    # Foxglove and PlotJuggler): state 0 is position x, state 1 velocity x.
    output.frame.position: [0]
    output.frame.velocity: [1]
    output.markers.enabled: true
    output.markers.truth_topic: /target/ground_truth
    output.plot.enabled: true

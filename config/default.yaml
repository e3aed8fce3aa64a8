# The demo graph (rs-demo, make demo): a guidance-like tracking model at 100 Hz.
# States: position [m], velocity [m/s]; known input: the commanded acceleration [m/s^2];
# sensor: a position fix as geometry_msgs/Vector3Stamped (vector.x) with 0.5 m noise.
# x[k+1] = A x[k] + G u[k] + B w[k+1],  y[k] = C x[k] + D v[k]   (eq. 2.1, dt = 0.01 s).
# Matrices are flat row-major lists (ROS parameters cannot nest lists); write every number
# as a float (1.0, not 1): ROS parameters are strictly typed.
#
# Model error the estimator does not know about: the simulated airframe responds to the
# command with 80% of the nominal gain, its velocity decays slightly, and gusts make its
# acceleration noise four times the nominal one. The estimator assumes the nominal model.
# Over 20 seeds x 2000 samples (core batch filter) the measured cost (2.7) of the RS filter
# at θ = 2 is about 7% below the Kalman filter's (1.142 vs 1.224): the situation of Example 1
# of the paper, in a guidance-like model.
gauss_markov_simulator:
  ros__parameters:
    model.dt: 0.01
    model.A: [1.0, 0.01, 0.0, 0.995]
    model.B: [0.0005, 0.0, 0.0, 0.2]
    model.C: [1.0, 0.0]
    model.D: [0.5]
    model.G: [0.00004, 0.008]
    model.state_names: [position, velocity]
    model.state_units: [m, m/s]
    simulator.seed: 1
    simulator.rate: 100.0
    simulator.measurement.topic: /target/position
    simulator.measurement.type: geometry_msgs/msg/Vector3Stamped
    simulator.measurement.fields: [vector.x]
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
    model.C: [1.0, 0.0]
    model.D: [0.5]
    model.G: [0.00005, 0.01]
    model.state_names: [position, velocity]
    model.state_units: [m, m/s]
    filter.mode: rs
    filter.theta: 2.0
    filter.Q: [1.0, 0.0, 0.0, 0.01]       # risk on the position error; bound θ < 3.35
    filter.P0: [1.0, 0.0, 0.0, 1.0]
    measurements.names: [position]
    measurements.position.topic: /target/position
    measurements.position.type: geometry_msgs/msg/Vector3Stamped
    measurements.position.fields: [vector.x]
    measurements.position.qos: sensor_data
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

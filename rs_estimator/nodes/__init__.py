"""rclpy layers around the pipeline and the plant: ``estimator_node``, ``simulator_node``.

Thin by design: parameters, adapters, publishers and services; the estimation itself is in
:mod:`rs_estimator.pipeline`, shared with the offline replay.
"""

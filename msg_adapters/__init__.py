"""msg_adapters: ROS messages <-> (stamp_ns, numpy vectors), with no rclpy import.

Plain attribute access only, so the same code serves rclpy messages, messages decoded from
MCAP by mcap-ros2-support, and simple fakes. Field specs are validated against the message
type once, at start-up (:func:`compile_reader`); the hot path does no string parsing.
"""

from msg_adapters.fields import (FieldSpec, MessageReader, MessageWriter, compile_reader,
                                 compile_writer, parse_spec, set_stamp)
from msg_adapters.outputs import (ModelLayout, VectorCovLayout, decode_diagnostics,
                                  decode_indexed, decode_probabilities, decode_vector_cov,
                                  fill_diagnostics, fill_vector, matrix_names,
                                  probability_names, stamp_of)
from msg_adapters.types import FieldSpecError, fields_of, has_header, normalize_type

__all__ = [
    'FieldSpec', 'FieldSpecError', 'MessageReader', 'MessageWriter', 'ModelLayout',
    'VectorCovLayout', 'compile_reader', 'compile_writer', 'decode_diagnostics',
    'decode_indexed', 'decode_probabilities', 'decode_vector_cov', 'fields_of',
    'fill_diagnostics', 'fill_vector', 'has_header', 'matrix_names', 'normalize_type',
    'parse_spec', 'probability_names', 'set_stamp', 'stamp_of',
]

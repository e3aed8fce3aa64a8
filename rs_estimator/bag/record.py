"""``rs-bag record``: bags from the simulator run offline, or from live topics of a graph.

Offline, the plant (2.1) is stepped by :class:`~rs_estimator.plant.PlantSimulator` from the
seed, exactly as the simulator node steps it, and every sample k is written at the stamp
``start + k·round(10⁹/rate)`` ns (header stamp = log time): the measurement y_k first, then
the ground truth x_k (``sensor_msgs/JointState``, names = state names), then the known input
u_k if there is one -- so a reader applies u_k only from step k+1, as (2.1) does. Nothing
depends on the wall clock: equal config and seed give byte-equal bags.

Live recording (rclpy imported only then) subscribes to the named topics with their
publishers' type, waits for the publishers, and writes every serialized message as received
(log time = receive time of the node's clock, so use_sim_time records sim time). It also
records /parameter_events, /diagnostics, the estimator node's outputs and, with sim time,
/clock, so that ``rs-bag replay`` can apply the node's parameter changes where they happened
and be compared with what the node published.
"""

from __future__ import annotations

import sys
import time
from typing import Dict, Optional, Sequence

import numpy as np

from rs_estimator.bag.bag import BagWriter, QosProfile
from rs_estimator.plant import PlantSimulator

GROUND_TRUTH_TYPE = 'sensor_msgs/msg/JointState'


def stamps_ns(start_ns: int, rate: float, k: np.ndarray) -> np.ndarray:
    """Sample stamps start + k·round(10⁹/rate) ns, as the simulator node stamps them."""
    return start_ns + np.asarray(k, dtype=np.int64) * int(round(1e9 / rate))


def spec_columns(type_name: str, fields: Sequence[str], values: np.ndarray, topic: str = '?'
                 ) -> Dict[str, np.ndarray]:
    """Columns (see :mod:`cdr`) that put values (T, n) into the field specs, like
    :func:`msg_adapters.compile_writer` does for one message."""
    from msg_adapters import parse_spec
    cols: Dict[str, np.ndarray] = {}
    pos = 0
    T = values.shape[0]
    for text in fields:
        s = parse_spec(text, type_name, topic)
        if not s.is_array:
            cols[s.path] = values[:, pos]
            pos += 1
            continue
        n = s.size if s.size is not None else values.shape[1] - pos
        end = s.start + n
        arr = cols.get(s.path)
        if arr is None:
            arr = np.zeros((T, end))
        elif arr.shape[1] < end:
            arr = np.concatenate([arr, np.zeros((T, end - arr.shape[1]))], axis=1)
        arr[:, s.start:end] = values[:, pos:pos + n]
        cols[s.path] = arr
        pos += n
    return cols


def stamp_columns(stamps: np.ndarray, frame_id: str) -> Dict[str, object]:
    return {'header.stamp.sec': stamps // 1_000_000_000,
            'header.stamp.nanosec': stamps % 1_000_000_000, 'header.frame_id': frame_id}


def simulate_arrays(sim_config, steps: int, seed: Optional[int] = None):
    """(X (T, N), Y (T, P), U (T, U) or None) of the simulator config, streamed like the node."""
    seed = sim_config.seed if seed is None else seed
    plant = PlantSimulator(sim_config.schedule, seed=seed, x0=sim_config.x0)
    m0 = sim_config.model
    X = np.empty((steps, m0.n_states))
    Y = np.empty((steps, m0.n_outputs))
    U = None
    if sim_config.control_at(0) is not None:
        U = np.empty((steps, m0.n_inputs))
    for k in range(steps):
        u = sim_config.control_at(k)
        if U is not None:
            U[k] = u
        X[k], Y[k] = plant.step(u)
    return X, Y, U


def record_simulation(sim_config, out: str, steps: int, seed: Optional[int] = None,
                      start_time: Optional[float] = None, overwrite: bool = False,
                      compression: str = 'zstd') -> dict:
    """Write the simulator's run of ``steps`` samples to the bag ``out``; returns metadata."""
    from msg_adapters import has_header
    if steps < 1:
        raise ValueError(f'steps must be >= 1, got {steps}')
    X, Y, U = simulate_arrays(sim_config, steps, seed)
    start_ns = sim_config.start_time_ns if start_time is None else int(round(start_time * 1e9))
    if start_ns <= 0:
        start_ns = 1_000_000_000   # a zero header stamp is rejected by the estimator
    st = stamps_ns(start_ns, sim_config.rate, np.arange(steps))
    mc = sim_config.measurement
    qos_meas = QosProfile(reliability='best_effort' if mc.qos.profile != 'reliable' else
                          'reliable', depth=mc.qos.depth)
    with BagWriter(out, overwrite=overwrite, compression=compression) as w:
        w.add_topic(mc.topic, mc.type, (qos_meas,))
        w.add_topic(sim_config.ground_truth_topic, GROUND_TRUTH_TYPE)
        if U is not None and sim_config.control_topic:
            w.add_topic(sim_config.control_topic, sim_config.control_type)
        # Blocks of ~64k samples keep memory flat for long runs; each block is flushed in
        # stamp order (measurement, truth, control at equal stamps).
        for a in range(0, steps, 65536):
            b = min(steps, a + 65536)
            s = st[a:b]
            cols = spec_columns(mc.type, mc.fields, Y[a:b], mc.topic)
            if has_header(mc.type):
                cols.update(stamp_columns(s, sim_config.frame_id))
            w.write_columns(mc.topic, s, cols)
            gt = stamp_columns(s, sim_config.frame_id)
            gt['name'] = list(sim_config.state_names)
            gt['position'] = X[a:b]
            w.write_columns(sim_config.ground_truth_topic, s, gt)
            if U is not None and sim_config.control_topic:
                cc = spec_columns(sim_config.control_type, sim_config.control_fields, U[a:b],
                                  sim_config.control_topic)
                if has_header(sim_config.control_type):
                    cc.update(stamp_columns(s, sim_config.frame_id))
                w.write_columns(sim_config.control_topic, s, cc)
            w.flush()
    from rs_estimator.bag.bag import BagReader
    return BagReader(out).metadata


# ----------------------------------------------------------------------------- live

def _qos_name(value) -> str:
    return str(getattr(value, 'name', value)).lower().replace('system_default', 'keep_last')


# Recorded beside the topics asked for, so that a replay can reproduce the live run: the
# parameter changes (``rs-bag replay`` applies the estimator's), the diagnostics, and the
# estimator's outputs (what the node published, to compare the replay with).
EXTRA_TOPICS = {'/parameter_events': 'rcl_interfaces/msg/ParameterEvent',
                '/diagnostics': 'diagnostic_msgs/msg/DiagnosticArray'}
OUTPUTS = ('state', 'prediction', 'model')
OUTPUT_TYPE = 'sensor_msgs/msg/JointState'


def live_topics(topics: Sequence[str], estimators: Sequence[str] = ('rs_estimator',),
                use_sim_time: bool = False) -> Dict[str, Optional[str]]:
    """Topic -> type (None: the publisher's) of a live recording: the topics asked for,
    then /parameter_events, /diagnostics, every estimator's outputs and, with sim time,
    /clock."""
    out: Dict[str, Optional[str]] = {t: None for t in topics}
    for t, ty in EXTRA_TOPICS.items():
        out.setdefault(t, ty)
    for e in estimators:
        ns = '/' + e.strip('/')
        for k in OUTPUTS:
            out.setdefault(f'{ns}/{k}', OUTPUT_TYPE)
    if use_sim_time:
        out.setdefault('/clock', 'rosgraph_msgs/msg/Clock')
    return out


def record_live(out: str, topics: Sequence[str], duration: Optional[float] = None,
                count: Optional[int] = None, wait: float = 10.0, overwrite: bool = False,
                log=print, estimators: Sequence[str] = ('rs_estimator',),
                use_sim_time: bool = False) -> dict:
    """Record ``topics`` of the running graph until ``duration`` s or ``count`` messages
    (total), or Ctrl-C; the bag is closed properly in every case.

    The topics asked for must have a publisher within ``wait`` s; the extra topics of
    :func:`live_topics` are recorded whenever they are published. With ``use_sim_time``
    the recorder's clock -- and so every log time -- is /clock's.
    """
    import rclpy
    from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
    from rclpy.parameter import Parameter
    from rclpy.qos import QoSProfile, ReliabilityPolicy, DurabilityPolicy, HistoryPolicy
    from rs_estimator.bag.msgdef import message_class as get_message

    plan = live_topics(topics, estimators, use_sim_time)
    rclpy.init(args=None)
    node = rclpy.create_node('rs_bag_recorder', parameter_overrides=[
        Parameter('use_sim_time', Parameter.Type.BOOL, bool(use_sim_time))])
    writer = None
    received = {'n': 0}
    try:
        deadline = time.monotonic() + wait
        types: Dict[str, str] = {t: ty for t, ty in plan.items() if ty is not None}
        while time.monotonic() < deadline and not all(t in types for t in topics):
            for name, tl in node.get_topic_names_and_types():
                if name in topics and tl:
                    types[name] = tl[0]
            if not all(t in types for t in topics):
                rclpy.spin_once(node, timeout_sec=0.1)
        missing = [t for t in topics if t not in types]
        if missing:
            raise TimeoutError(f'no publisher for {missing} within {wait} s; the graph has: '
                               f'{sorted(n for n, _ in node.get_topic_names_and_types())}')
        writer = BagWriter(out, overwrite=overwrite)
        subs = []
        for topic in plan:
            try:
                cls = get_message(types[topic])
            except (ImportError, AttributeError, ValueError):
                if topic in topics:
                    raise
                continue                # an extra topic whose type is not installed here
            infos = node.get_publishers_info_by_topic(topic)
            profiles = []
            # A reliable subscriber does not match a best-effort publisher: reliable only
            # when every publisher seen is (and for the extras nobody publishes yet, the
            # parameter events and diagnostics, which rclpy always publishes reliably).
            reliable = topic in EXTRA_TOPICS if not infos else True
            for info in infos:
                q = info.qos_profile
                profiles.append(QosProfile(
                    history='keep_last', depth=int(q.depth) or 10,
                    reliability=_qos_name(q.reliability),
                    durability=_qos_name(q.durability)))
                reliable = reliable and q.reliability == ReliabilityPolicy.RELIABLE
            writer.add_topic(topic, types[topic], tuple(profiles) or (QosProfile(),))
            sub_qos = QoSProfile(depth=1000, history=HistoryPolicy.KEEP_LAST,
                                 reliability=ReliabilityPolicy.RELIABLE if reliable
                                 else ReliabilityPolicy.BEST_EFFORT,
                                 durability=DurabilityPolicy.VOLATILE)

            def cb(data, info, topic=topic):
                # publish time: the sender's source timestamp (as rosbag2 records it), which
                # orders the estimator's parameter events against the measurements even when
                # this process is slow to take them (a replay applies them by it)
                sent = info.get('source_timestamp') or None if isinstance(info, dict) else None
                writer.write(topic, node.get_clock().now().nanoseconds, data, sent)
                received['n'] += 1

            subs.append(node.create_subscription(cls, topic, cb, sub_qos, raw=True))
        log(f'recording {list(plan)} to {out}', file=sys.stderr)
        ex = SingleThreadedExecutor()
        ex.add_node(node)
        t_end = None if duration is None else time.monotonic() + duration
        try:
            while True:
                if t_end is not None and time.monotonic() >= t_end:
                    break
                if count is not None and received['n'] >= count:
                    break
                ex.spin_once(timeout_sec=0.05)
        except (KeyboardInterrupt, ExternalShutdownException):
            log('interrupted; closing the bag', file=sys.stderr)
    except BaseException:
        if writer is not None:
            writer.discard()
            writer = None
        raise
    finally:
        meta = writer.close() if writer is not None else None
        node.destroy_node()
        if rclpy.ok():
            rclpy.shutdown()
    return meta

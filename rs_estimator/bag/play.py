"""``rs-bag play``: publish a bag into a live graph with its recorded timing and /clock.

Every message goes out as its recorded serialized bytes (no decode) on a publisher of its
type, at wall time ``start + (t - t_first) / rate``; before it, /clock
(``rosgraph_msgs/Clock``) is set to the message's log time, so nodes with use_sim_time see
the bag's time. ``--loop`` starts over, and the clock jumps back to the first stamp: the
estimator's time-jump reset (``time.jump_threshold``) is what handles that.
Publishers are reliable (they match reliable and best-effort subscribers) with a deep queue,
and playback can wait until every topic has a subscriber, since anything published before
discovery completes is lost. A topic whose recorded publishers all offered transient_local
durability (a latched topic, e.g. /tf_static) is played transient_local with the largest
recorded depth, as rosbag2 does: a volatile publisher would not match its transient_local
subscribers at all.
"""

from __future__ import annotations

import sys
import time
from typing import List, Optional, Sequence, Tuple, Union

import numpy as np
import yaml

from rs_estimator.bag.bag import BagReader
from rs_estimator.bag.mcap_io import BagError


def load_messages(bag: Union[str, BagReader], topics: Optional[Sequence[str]] = None,
                  log=print) -> Tuple[List[Tuple[int, str, bytes]], dict, Optional[BagError]]:
    """(log_time, topic, payload) in bag order, the topic types, and a read error if any.
    ``bag``: a path or an open :class:`BagReader`.

    Service-event, action and non-CDR topics are skipped with a line saying so, unless
    ``topics`` names them."""
    reader = bag if isinstance(bag, BagReader) else BagReader(bag)
    info = reader.topics()
    for t, i in info.items():
        if not i.readable and (topics is None or t not in topics):
            what = f'{i.encoding}-encoded, not cdr' if i.encoding != 'cdr' else \
                f'a {i.kind} topic ({i.type})'
            log(f'rs-bag play: skipping {t}: {what}', file=sys.stderr)
    out = []
    error = None
    try:
        for names, types, blk in reader.blocks(topics):
            payloads = blk.payloads()
            for c, lt, p in zip(blk.channel.tolist(), blk.log_time.tolist(), payloads):
                out.append((int(lt), names[c], p))
    except BagError as exc:
        error = exc
    types = {t: i.type for t, i in info.items()
             if (topics is None and i.readable) or (topics is not None and t in topics)}
    return out, types, error


# rmw's numeric durability, as older rosbag2 versions wrote it into offered_qos_profiles
_TRANSIENT_LOCAL = ('transient_local', 1)


def latched_depth(qos_text: str) -> Optional[int]:
    """The queue depth to play a topic with transient_local durability, or None to play it
    volatile: only when every recorded publisher offered transient_local (unparsable or
    missing QoS text plays volatile, the default)."""
    try:
        profiles = yaml.safe_load(qos_text) if qos_text else None
    except yaml.YAMLError:
        return None
    if not isinstance(profiles, list) or not profiles or \
            not all(isinstance(p, dict) for p in profiles):
        return None
    if not all(p.get('durability') in _TRANSIENT_LOCAL for p in profiles):
        return None
    depths = [p.get('depth') for p in profiles]
    return max([d for d in depths if isinstance(d, int) and d > 0] or [1])


def play(bag: str, rate: float = 1.0, loop: bool = False, start_offset: float = 0.0,
         topics: Optional[Sequence[str]] = None, clock: bool = True,
         wait_for_subscribers: float = 0.0, max_loops: Optional[int] = None,
         log=print, errors: Optional[list] = None) -> int:
    """Play the bag; returns the number of messages published. Ctrl-C stops cleanly.

    A topic whose type is not installed is skipped with one line; damage in the bag is
    reported, everything before it is played, and the error is appended to ``errors``."""
    import rclpy
    import rclpy.duration
    from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
    from rosgraph_msgs.msg import Clock
    from rs_estimator.bag.msgdef import message_class as get_message

    if rate <= 0:
        raise ValueError(f'rate must be > 0, got {rate}')
    reader = BagReader(bag)
    msgs, types, error = load_messages(reader, topics, log=log)
    latched = {t: d for t, i in reader.topics().items()
               if t in types and (d := latched_depth(i.qos)) is not None}
    if error is not None:
        log(f'rs-bag play: damaged: {error}; playing the {len(msgs)} messages before it',
            file=sys.stderr)
        if errors is not None:
            errors.append(error)
    classes = {}
    for t, ty in types.items():
        try:
            classes[t] = get_message(ty)
        except (ImportError, AttributeError, ValueError):
            log(f'rs-bag play: skipping {t}: type {ty} is not installed', file=sys.stderr)
    msgs = [m for m in msgs if m[1] in classes or m[1] == '/clock']
    if not msgs:
        raise BagError(f'{bag}: nothing to play')
    t_first = msgs[0][0]
    t0 = t_first + int(round(start_offset * 1e9))
    msgs = [m for m in msgs if m[0] >= t0]
    if not msgs:
        raise BagError(f'{bag}: start offset {start_offset} s is past the end of the bag')
    t0 = msgs[0][0]

    rclpy.init(args=None)
    node = rclpy.create_node('rs_bag_player')
    published = 0
    try:
        qos = QoSProfile(depth=1000, history=HistoryPolicy.KEEP_LAST,
                         reliability=ReliabilityPolicy.RELIABLE,
                         durability=DurabilityPolicy.VOLATILE)
        pubs = {}
        for t, cls in classes.items():
            if t == '/clock':
                continue
            depth = latched.get(t)
            pubs[t] = node.create_publisher(cls, t, qos if depth is None else QoSProfile(
                depth=depth, history=HistoryPolicy.KEEP_LAST,
                reliability=ReliabilityPolicy.RELIABLE,
                durability=DurabilityPolicy.TRANSIENT_LOCAL))
        clock_pub = node.create_publisher(Clock, '/clock', QoSProfile(
            depth=10, reliability=ReliabilityPolicy.RELIABLE)) if clock else None
        if wait_for_subscribers > 0:
            deadline = time.monotonic() + wait_for_subscribers
            while time.monotonic() < deadline and \
                    any(p.get_subscription_count() == 0 for p in pubs.values()):
                rclpy.spin_once(node, timeout_sec=0.05)
            missing = [t for t, p in pubs.items() if p.get_subscription_count() == 0]
            if missing:
                log(f'warning: no subscriber on {missing} after {wait_for_subscribers} s',
                    file=sys.stderr)
        stamps = np.array([m[0] for m in msgs], dtype=np.int64)
        loops = 0
        clock_msg = Clock()
        while True:
            start = time.monotonic()
            last_clock = None
            for i, (lt, topic, data) in enumerate(msgs):
                due = start + (stamps[i] - t0) / 1e9 / rate
                delay = due - time.monotonic()
                if delay > 0:
                    time.sleep(delay)
                if clock_pub is not None and lt != last_clock:
                    clock_msg.clock.sec = int(lt // 1_000_000_000)
                    clock_msg.clock.nanosec = int(lt % 1_000_000_000)
                    clock_pub.publish(clock_msg)
                    last_clock = lt
                if topic in pubs:
                    pubs[topic].publish(data)
                    published += 1
            loops += 1
            if not loop or (max_loops is not None and loops >= max_loops):
                break
        for p in pubs.values():     # reliable: let the last samples be acknowledged
            p.wait_for_all_acked(rclpy.duration.Duration(seconds=2.0))
    except KeyboardInterrupt:
        log('interrupted', file=sys.stderr)
    finally:
        node.destroy_node()
        if rclpy.ok():
            rclpy.shutdown()
    return published

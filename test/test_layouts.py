"""The Foxglove and PlotJuggler layouts (layouts/, installed under share/rs_estimator/layouts)
parse, and name only topics and fields that the demo graph's nodes publish.

The demo graph (rs-demo's graph config on config/default.yaml: simulator, RS and KF
estimators) runs as separate processes; this process asks the ROS graph which topics have
publishers and of which type, takes one message of each topic a layout names, and resolves:

- Foxglove message paths (``/topic.field.sub[i]``) on the message: each must reach a number;
  a label ending in ``(name)`` on a JointState path must be the ``name`` at that index;
- PlotJuggler curve names against the series PlotJuggler's ROS parser makes of the message
  (plotjuggler_plugins/ParserROS/ros_parser.cpp: JointState ``<topic>/<name>/position``,
  DiagnosticArray ``<topic>/<hardware_id>/<status name>/<key>`` for values that parse as
  numbers).
"""

import importlib
import json
import math
import os
import re
import xml.etree.ElementTree as ET

import pytest

from ros_helpers import CONFIG_DIR, NodeProcess, REPO, spin_until

LAYOUTS = os.path.join(REPO, 'layouts')
FOXGLOVE = os.path.join(LAYOUTS, 'rs_demo.foxglove.json')
PLOTJUGGLER = os.path.join(LAYOUTS, 'rs_demo.plotjuggler.xml')
_PATH = re.compile(r'^(?P<field>[A-Za-z_][A-Za-z0-9_]*)(\[(?P<index>\d+)\])?$')


def _panel_ids(tree):
    if isinstance(tree, str):
        return [tree]
    return _panel_ids(tree['first']) + _panel_ids(tree['second'])


def foxglove_references():
    """(message paths with their labels, 3D panel topics) of the Foxglove layout."""
    with open(FOXGLOVE, encoding='utf-8') as f:
        doc = json.load(f)
    ids = _panel_ids(doc['layout'])
    assert sorted(ids) == sorted(doc['configById']), 'every panel placed, none missing'
    paths, topics = [], set()
    for pid, cfg in doc['configById'].items():
        if pid.startswith('Plot!'):
            assert cfg['paths'], pid
            paths += [(p['value'], p.get('label', '')) for p in cfg['paths']]
        elif pid.startswith('3D!'):
            topics |= set(cfg['topics'])
        else:
            raise AssertionError(f'unexpected panel {pid}')
    return paths, topics


def plotjuggler_references():
    """(curve names, subscribed topics) of the PlotJuggler layout."""
    root = ET.parse(PLOTJUGGLER).getroot()
    curves = [c.get('name') for c in root.iter('curve')]
    plugin = next(p for p in root.iter('plugin') if p.get('ID') == 'ROS2 Topic Subscriber')
    topics = [t.get('name') for t in plugin.iter('topic')]
    assert curves and topics
    return curves, topics


def split_path(path, topics):
    """Foxglove: the longest published topic the path starts with, and the field path."""
    best = max((t for t in topics if path == t or path.startswith(t + '.')), key=len,
               default=None)
    assert best is not None, f'{path}: no published topic'
    return best, path[len(best) + 1:]


def resolve(msg, fields):
    value = msg
    for part in fields.split('.'):
        m = _PATH.match(part)
        assert m, part
        value = getattr(value, m.group('field'))
        if m.group('index') is not None:
            value = value[int(m.group('index'))]
    return value


def plotjuggler_series(topic, type_name, msg):
    """The numeric series PlotJuggler's ROS parser makes of one message (the types used)."""
    series = set()
    if type_name == 'sensor_msgs/msg/JointState':
        series |= {f'{topic}/header/stamp/sec', f'{topic}/header/stamp/nanosec'}
        for name, _ in zip(msg.name, msg.position):
            series.add(f'{topic}/{name}/position')
    elif type_name == 'diagnostic_msgs/msg/DiagnosticArray':
        series |= {f'{topic}/header/stamp/sec', f'{topic}/header/stamp/nanosec'}
        for st in msg.status:
            prefix = f'{topic}/{st.hardware_id}/{st.name}' if st.hardware_id else \
                f'{topic}/{st.name}'
            series.add(f'{prefix}/level')
            for kv in st.values:
                try:
                    float(kv.value)
                except ValueError:
                    continue            # a string series: not plottable
                series.add(f'{prefix}/{kv.key}')
    else:
        raise AssertionError(f'no PlotJuggler model for {type_name}')
    return series


def test_layouts_parse_and_reference_consistently():
    paths, topics3d = foxglove_references()
    curves, pj_topics = plotjuggler_references()
    assert len(paths) >= 15 and topics3d
    # every PlotJuggler curve belongs to a subscribed topic
    for c in curves:
        assert any(c.startswith(t + '/') for t in pj_topics), c


@pytest.mark.ros
def test_layouts_name_only_what_the_demo_graph_publishes(ros_domain, tmp_path):
    import rclpy
    from rclpy.qos import QoSProfile, ReliabilityPolicy

    from rs_estimator.demo import write_graph_config

    graph = write_graph_config(os.path.join(CONFIG_DIR, 'default.yaml'), str(tmp_path))
    procs = [NodeProcess('estimator_node', ros_domain, ['--params-file', graph]),
             NodeProcess('estimator_node', ros_domain,
                         ['-r', '__node:=kf_estimator', '--params-file', graph]),
             NodeProcess('simulator_node', ros_domain, ['--params-file', graph])]
    paths, topics3d = foxglove_references()
    curves, pj_topics = plotjuggler_references()
    rclpy.init()
    node = rclpy.create_node('layout_probe')
    try:
        published = {}

        def graph_has_everything():
            for p in procs:
                assert p.proc.poll() is None, p.output()
            published.clear()
            for name, types in node.get_topic_names_and_types():
                if node.count_publishers(name):
                    published[name] = types
            return set(pj_topics) | topics3d <= set(published) and all(
                any(p == t or p.startswith(t + '.') for t in published) for p, _ in paths)
        spin_until(node, graph_has_everything, 60.0, what='the layouts\' topics published')
        fox_topics = {split_path(p, published)[0] for p, _ in paths}
        wanted = fox_topics | set(pj_topics) | topics3d
        latest = {}
        qos = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)
        for topic in sorted(wanted):
            assert len(published[topic]) == 1, (topic, published[topic])
            pkg, _, name = published[topic][0].split('/')
            cls = getattr(importlib.import_module(f'{pkg}.msg'), name)

            def keep(msg, topic=topic):
                if topic == '/diagnostics':
                    # the status of the node the layout names (both estimators publish)
                    if not any(st.hardware_id == '/rs_estimator' and any(
                            kv.key == 'nis_window_mean' for kv in st.values)
                            for st in msg.status):
                        return
                latest[topic] = msg
            node.create_subscription(cls, topic, keep, qos)
        spin_until(node, lambda: set(latest) >= wanted, 60.0,
                   what=f'a message on each of {sorted(wanted)}')

        for path, label in paths:
            topic, fields = split_path(path, published)
            value = resolve(latest[topic], fields)
            assert isinstance(value, float) and math.isfinite(value), (path, value)
            m = re.search(r'\(([^()]+)\)$', label)
            if published[topic][0] == 'sensor_msgs/msg/JointState' and m:
                index = int(re.search(r'\[(\d+)\]$', fields).group(1))
                assert latest[topic].name[index] == m.group(1), (path, label)
        series = set()
        for topic in pj_topics:
            series |= plotjuggler_series(topic, published[topic][0], latest[topic])
        missing = [c for c in curves if c not in series]
        assert not missing, (missing, sorted(series))
    finally:
        node.destroy_node()
        rclpy.try_shutdown()
        for p in reversed(procs):
            p.stop()

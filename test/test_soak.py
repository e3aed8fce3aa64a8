"""The 20-second soak (the CI version of bench/soak_node.py): the estimator node at 1 kHz
across processes with reliable QoS. Zero lost messages, the node's own count equal to what
was sent, bounded RSS growth after warm-up; RSS and latency percentiles are printed (run
with ``-s`` to see the table), never asserted on (the machine is shared)."""

import os
import sys

import pytest

sys.path.insert(0, os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))),
                                'bench'))

import soak_node  # noqa: E402

RSS_GROWTH_LIMIT_KB = 8 * 1024
"""After the warm-up the node allocates nothing per message that it keeps; 8 MB over 20 s
(20000 messages, 400 B each if it kept every one) leaves room for allocator noise."""


@pytest.mark.ros
@pytest.mark.slow
def test_soak_20s_1khz(ros_domain):
    r = soak_node.soak(duration=20.0, rate=1000.0, domain=ros_domain, warmup=2.0)
    print()
    print(soak_node.table(r))
    print(f"RSS samples (s, kB): {r['rss_samples'][:3]} ... {r['rss_samples'][-3:]}")
    assert r['sent'] == 20000
    assert r['lost'] == 0 and r['received'] == r['sent']
    assert r['duplicates'] == 0 and r['unknown'] == 0
    assert r['node_received'] == r['sent'] and r['node_steps'] == r['sent']
    assert r['node_rejected'] == 0
    assert r['rss_start_kb'] and r['rss_end_kb']
    assert r['rss_end_kb'] - r['rss_start_kb'] < RSS_GROWTH_LIMIT_KB, r['rss_samples']

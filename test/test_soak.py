"""The soak's CI version (bench/soak_node.py runs it for 600 s): the estimator node at 1 kHz
across processes with reliable QoS for 6 s. Zero lost messages, the node's own count equal to
what was sent, bounded RSS growth after warm-up; RSS and latency percentiles are printed (run
with ``-s`` to see the table), never asserted on (the machine is shared)."""

import os
import sys

import pytest

sys.path.insert(0, os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))),
                                'bench'))

import soak_node  # noqa: E402

DURATION, RATE, WARMUP = 6.0, 1000.0, 2.0
RSS_GROWTH_LIMIT_KB = 2048
"""After the warm-up the node allocates nothing per message that it keeps; 2 MB over the 4000
messages after warm-up is 512 B a message (the 20 s run this replaces allowed 8 MB over 18000,
466 B). Measured here: 56 kB growth on a quiet machine, 1.0 MB at load 4 with a backlog; a
node keeping each estimate it publishes grew 5.6 MB over those 4 s."""


@pytest.mark.ros
@pytest.mark.slow
def test_soak_6s_1khz(ros_domain):
    r = soak_node.soak(duration=DURATION, rate=RATE, domain=ros_domain, warmup=WARMUP)
    print()
    print(soak_node.table(r))
    print(f"RSS samples (s, kB): {r['rss_samples'][:3]} ... {r['rss_samples'][-3:]}")
    assert r['sent'] == int(DURATION * RATE)
    assert r['lost'] == 0 and r['received'] == r['sent']
    assert r['duplicates'] == 0 and r['unknown'] == 0
    assert r['node_received'] == r['sent'] and r['node_steps'] == r['sent']
    assert r['node_rejected'] == 0
    assert r['rss_start_kb'] and r['rss_end_kb']
    assert r['rss_end_kb'] - r['rss_start_kb'] < RSS_GROWTH_LIMIT_KB, r['rss_samples']

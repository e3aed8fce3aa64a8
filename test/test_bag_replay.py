"""rs-bag replay: the pipeline over a bag equals the core batch filter on the same data.

The data are regenerated independently of the bag with the core simulator (same seed), and
the reference estimates come from ``filters.batch_filter``; output bags are read back with
rosbags. A bag written by rosbags' own rosbag2 writer (MCAP storage) is replayed too.
"""

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from conftest import write_rosbags_vector_bag
from rs_estimator.bag.bag import BagTopicError
from rs_estimator.bag.record import record_simulation
from rs_estimator.bag.replay import replay, variants
from rs_estimator.config import load_simulator_config
from rs_estimator.filters import batch_filter
from rs_estimator.metrics import measured_cost, output_error
from rs_estimator.plant import PlantSimulator

REPO = Path(__file__).resolve().parents[1]
RS_BAG = [sys.executable, '-m', 'rs_estimator.bag.cli']

PLANT = {'model.dt': 0.01, 'model.A': [1.0], 'model.B': [1.0], 'model.C': [1.0], 'model.D': [1.0],
         'simulator.seed': 5, 'simulator.rate': 100.0, 'simulator.start_time': 10.0}
FILTER = {'model.dt': 0.01, 'model.A': [0.9], 'model.B': [1.0], 'model.C': [1.0], 'model.D': [1.2],
          'filter.mode': 'rs', 'filter.theta': 0.5, 'filter.P0': [2.0], 'filter.x0': [0.3],
          'measurements.names': ['y'], 'measurements.y.topic': '/measurement',
          'measurements.y.type': 'geometry_msgs/msg/Vector3Stamped',
          'measurements.y.fields': ['vector.x']}
T = 400


def _truth(plant_params, T, U=None):
    cfg = load_simulator_config(plant_params)
    sim = PlantSimulator(cfg.schedule, seed=cfg.seed, x0=cfg.x0)
    X, Y = [], []
    for k in range(T):
        x, y = sim.step(None if U is None else U[k])
        X.append(x)
        Y.append(y)
    return np.array(X), np.array(Y)


# Replay steps the node's pipeline: each filter's reference step until the Riccati
# converges, then its fixed gain (rs_estimator.fast), equal to the reference to ~1e-13.
FAST = dict(rtol=1e-12, atol=1e-12)


def _reference(cfg, Y, theta, U=None):
    m = cfg.model
    return batch_filter(m.A, m.BBt, m.C, m.DDt, Y, theta=theta, Q=cfg.filter.Q,
                        x0=cfg.filter.x0, P0=cfg.filter.P0, G=m.G, U=U)


@pytest.fixture(scope='module')
def sim_bag(tmp_path_factory):
    out = str(tmp_path_factory.mktemp('bags') / 'sim')
    record_simulation(load_simulator_config(PLANT), out, T)
    return out


def _read_states(path, topic):
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore
    xs, stamps = [], []
    with AnyReader([Path(path)], default_typestore=get_typestore(Stores.ROS2_JAZZY)) as r:
        conns = [c for c in r.connections if c.topic == topic]
        for c, t, raw in r.messages(connections=conns):
            m = r.deserialize(raw, c.msgtype)
            xs.append(np.array(m.position))
            stamps.append(t)
    return np.array(xs), np.array(stamps)


def test_step_engine_equals_batch_filter(sim_bag, tmp_path):
    X, Y = _truth(PLANT, T)
    vs = variants(FILTER, compare=['kf', 'rs'])
    out = str(tmp_path / 'out')
    res = replay(sim_bag, vs, output=out, engine='step', progress=False)
    assert res.engine == 'step' and res.error is None
    for r, theta in zip(res.results, (0.0, 0.5)):
        ref = _reference(vs[0].config, Y, theta)
        assert np.array_equal(r.y[:, 0], Y[:, 0])
        # the node's step path: the reference step, then its fixed gain (~1e-13)
        np.testing.assert_allclose(r.x, ref, err_msg=r.label, **FAST)
        # the scores printed are (2.7) and the output error on these estimates
        assert r.cost == measured_cost(X, r.x)
        assert r.output_error == output_error(Y, r.x, vs[0].config.model.C)
        assert r.cost == pytest.approx(measured_cost(X, ref), rel=1e-12)
        # and the output bag carries the same numbers, read by rosbags
        pos, stamps = _read_states(out, f'/{r.label}/state')
        assert np.array_equal(pos[:, 0], r.x[:, 0])
        assert np.array_equal(stamps, 10_000_000_000 + np.arange(T) * 10_000_000)
    # RS beats KF on Example 1's mismatched model for this record (as in Table 1)
    assert res.results[1].cost < res.results[0].cost


def test_batch_engine_matches_step_engine(sim_bag):
    vs = variants(FILTER, thetas=[0.0, 0.2, 0.5])
    step = replay(sim_bag, vs, engine='step', progress=False).results
    batch = replay(sim_bag, vs, engine='batch', progress=False).results
    for a, b in zip(step, batch):
        for name in ('x', 'P', 'x_pred', 'P_pred'):
            np.testing.assert_allclose(getattr(b, name), getattr(a, name), rtol=0, atol=1e-12)
        assert np.array_equal(a.stamps, b.stamps)
    assert replay(sim_bag, vs, progress=False).engine == 'batch'     # auto


def test_two_state_model_with_control(tmp_path):
    plant = {'model.dt': 0.02, 'model.A': [1.0, 0.02, 0.0, 0.95], 'model.B': [0.0, 0.0, 0.0, 0.2],
             'model.C': [1.0, 0.0], 'model.D': [0.3], 'model.G': [0.0, 0.02],
             'simulator.seed': 9, 'simulator.rate': 50.0, 'simulator.start_time': 5.0,
             'simulator.control.topic': '/cmd', 'simulator.control.profile': 'square',
             'simulator.control.period': 0.5}
    filt = {k: v for k, v in plant.items() if k.startswith('model.')}
    filt.update({'filter.mode': 'rs', 'filter.theta': 0.05, 'control.topic': '/cmd',
                 'control.type': 'geometry_msgs/msg/Vector3Stamped',
                 'control.fields': ['vector.x'], 'measurements.names': ['y'],
                 'measurements.y.topic': '/measurement'})
    cfg = load_simulator_config(plant)
    n = 250
    U = np.array([cfg.control_at(k) for k in range(n)])
    _, Y = _truth(plant, n, U)
    out = str(tmp_path / 'sim')
    record_simulation(cfg, out, n)
    vs = variants(filt, compare=['kf', 'rs'])
    step = replay(out, vs, engine='step', progress=False)
    batch = replay(out, vs, engine='batch', progress=False)
    for a, b, theta in zip(step.results, batch.results, (0.0, 0.05)):
        ref = _reference(vs[0].config, Y, theta, U)
        np.testing.assert_allclose(a.x, ref, **FAST)       # the pipeline
        for name in ('x', 'P', 'x_pred', 'P_pred'):
            np.testing.assert_allclose(getattr(b, name), getattr(a, name), rtol=0,
                                       atol=1e-12)


def test_bag_written_by_rosbags_is_replayed(tmp_path):
    rng = np.random.default_rng(4)
    Y = rng.standard_normal(300).cumsum() * 0.1
    path = write_rosbags_vector_bag(tmp_path / 'rosbags_bag', '/measurement', Y,
                                    3_000_000_000)
    vs = variants(FILTER, compare=['kf', 'rs'])
    for engine in ('step', 'batch'):
        res = replay(str(path), vs, engine=engine, progress=False)
        assert res.error is None
        for r, theta in zip(res.results, (0.0, 0.5)):
            ref = _reference(vs[0].config, Y[:, None], theta)
            np.testing.assert_allclose(r.x, ref, **FAST)
    # a bare .mcap (no metadata.yaml) replays the same
    mcap = next(path.glob('*.mcap'))
    res = replay(str(mcap), vs[:1], engine='step', progress=False)
    np.testing.assert_allclose(res.results[0].x, _reference(vs[0].config, Y[:, None], 0.0),
                               **FAST)


def test_missing_topic_and_wrong_type(sim_bag, tmp_path):
    cfg = dict(FILTER, **{'measurements.y.topic': '/imu'})
    with pytest.raises(BagTopicError) as e:
        replay(sim_bag, variants(cfg), progress=False)
    msg = str(e.value)
    assert "'/imu'" in msg and '/measurement [geometry_msgs/msg/Vector3Stamped] 400' in msg
    assert '/ground_truth [sensor_msgs/msg/JointState]' in msg
    cfg = dict(FILTER, **{'measurements.y.type': 'geometry_msgs/msg/PointStamped',
                          'measurements.y.fields': ['point.x']})
    with pytest.raises(BagTopicError, match='has type geometry_msgs/msg/Vector3Stamped, '
                                            'expected geometry_msgs/msg/PointStamped'):
        replay(sim_bag, variants(cfg), progress=False)
    # the CLI says the same and exits 2
    cfg_file = tmp_path / 'cfg.yaml'
    import yaml
    cfg_file.write_text(yaml.safe_dump({'rs_estimator': {'ros__parameters': cfg}}))
    r = subprocess.run(RS_BAG + ['replay', sim_bag, '--config', str(cfg_file)],
                       capture_output=True, text=True, cwd=REPO, timeout=120)
    assert r.returncode == 2 and 'expected geometry_msgs/msg/PointStamped' in r.stderr
    assert '/measurement [geometry_msgs/msg/Vector3Stamped]' in r.stderr


def test_truncated_bag_processes_everything_before_the_cut(sim_bag, tmp_path):
    src = next(Path(sim_bag).glob('*.mcap'))
    data = src.read_bytes()
    cut_dir = tmp_path / 'cut'
    cut_dir.mkdir()
    from mcap.reader import make_reader
    with open(src, 'rb') as f:
        chunk = make_reader(f).get_summary().chunk_indexes[0]
    # cut the (zstd) chunk at 60%: the complete frames before it must still be replayed
    (cut_dir / src.name).write_bytes(data[:chunk.chunk_start_offset +
                                          int(chunk.chunk_length * 0.6)])
    (cut_dir / 'metadata.yaml').write_text((Path(sim_bag) / 'metadata.yaml').read_text()
                                           .replace(src.parent.name, 'cut'))
    _, Y = _truth(PLANT, T)
    vs = variants(FILTER)
    res = replay(str(cut_dir / src.name), vs, output=str(tmp_path / 'o'), engine='step',
                 progress=False)
    assert res.error is not None and 'truncated' in str(res.error)
    r = res.results[0]
    n = r.x.shape[0]
    assert 0 < n < T
    np.testing.assert_allclose(r.x, _reference(vs[0].config, Y[:n], 0.5), **FAST)
    pos, _ = _read_states(tmp_path / 'o', '/rs_estimator/state')
    assert pos.shape[0] == n                 # the output bag is complete and closed
    # the CLI reports it and exits 1
    cfg_file = tmp_path / 'cfg.yaml'
    import yaml
    cfg_file.write_text(yaml.safe_dump({'rs_estimator': {'ros__parameters': FILTER}}))
    p = subprocess.run(RS_BAG + ['replay', str(cut_dir / src.name), '--config', str(cfg_file),
                                 '--quiet'], capture_output=True, text=True, cwd=REPO,
                       timeout=120)
    assert p.returncode == 1 and 'truncated at byte' in p.stdout


def test_cli_replay_compare_and_plot(sim_bag, tmp_path):
    import yaml
    cfg_file = tmp_path / 'cfg.yaml'
    cfg_file.write_text(yaml.safe_dump({'rs_estimator': {'ros__parameters': FILTER}}))
    X, Y = _truth(PLANT, T)
    vs = variants(FILTER)
    ref_kf = _reference(vs[0].config, Y, 0.0)
    p = subprocess.run(RS_BAG + ['replay', sim_bag, '--config', str(cfg_file), '--theta',
                                 '0,0.5', '--plot', str(tmp_path / 'png'), '--quiet'],
                       capture_output=True, text=True, cwd=REPO, timeout=120)
    assert p.returncode == 0, p.stderr
    line = next(ln for ln in p.stdout.splitlines() if ln.startswith('theta_0 '))
    assert f'{measured_cost(X, ref_kf):.6g}' in line
    for name in ('estimates.png', 'model.png'):
        assert (tmp_path / 'png' / name).read_bytes()[:8] == b'\x89PNG\r\n\x1a\n'

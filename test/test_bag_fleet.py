"""rs-bag replay of many bags: a row per bag and filter equal to the one-bag replay, a total
equal to the cost over all the bags' steps, a broken bag reported without stopping the
others, and the same rows on two Dask workers as in process."""

from pathlib import Path

import numpy as np
import pytest
import yaml

from rs_estimator.bag.cli import main
from rs_estimator.bag.fleet import find_bags, replay_many
from rs_estimator.bag.record import record_simulation
from rs_estimator.bag.replay import replay, variants
from rs_estimator.config import load_simulator_config
from rs_estimator.filters import batch_filter
from rs_estimator.plant import PlantSimulator

PLANT = {'model.dt': 0.01, 'model.A': [1.0], 'model.B': [1.0], 'model.C': [1.0], 'model.D': [1.0],
         'simulator.rate': 100.0, 'simulator.start_time': 10.0}
FILTER = {'model.dt': 0.01, 'model.A': [0.9], 'model.B': [1.0], 'model.C': [1.0], 'model.D': [1.2],
          'filter.mode': 'rs', 'filter.theta': 0.5, 'filter.P0': [2.0], 'filter.x0': [0.3],
          'measurements.names': ['y'], 'measurements.y.topic': '/measurement',
          'measurements.y.type': 'geometry_msgs/msg/Vector3Stamped',
          'measurements.y.fields': ['vector.x']}
SEEDS = {'flight_a': (3, 300), 'flight_b': (4, 250), 'flight_c': (9, 320)}


@pytest.fixture(scope='module')
def campaign(tmp_path_factory):
    root = tmp_path_factory.mktemp('campaign')
    for name, (seed, steps) in SEEDS.items():
        record_simulation(load_simulator_config({**PLANT, 'simulator.seed': seed}),
                          str(root / name), steps)
    cfg = root.parent / 'fleet_filter.yaml'
    cfg.write_text(yaml.safe_dump({'rs_estimator': {'ros__parameters': FILTER}}))
    return root, cfg


def _truth(seed, steps):
    cfg = load_simulator_config({**PLANT, 'simulator.seed': seed})
    sim = PlantSimulator(cfg.schedule, seed=cfg.seed, x0=cfg.x0)
    X, Y = zip(*(sim.step() for _ in range(steps)))
    return np.array(X), np.array(Y)


def _rows(stdout):
    """The table rows of the fleet report (not the timing line)."""
    return [ln for ln in stdout.splitlines()[1:]]


def test_rows_equal_one_bag_replays_and_the_total_pools_every_step(campaign):
    root, _ = campaign
    vs = variants(FILTER, thetas=[0.0, 0.5])
    bags = find_bags([str(root)])
    assert [Path(b).name for b in bags] == sorted(SEEDS)
    res = replay_many(bags, vs)
    assert not res.failed and len(res.rows) == 2 * len(bags)
    for bag in bags:
        one = replay(bag, vs, progress=False)
        for r, ref in zip([r for r in res.rows if r.bag == bag], one.results):
            assert (r.label, r.cost, r.output_error, r.steps) == \
                (ref.label, ref.cost, ref.output_error, one.truth_steps)
    for v, total in zip(vs, res.totals):            # independent: the filter on the truth
        errs = []
        for name, (seed, steps) in sorted(SEEDS.items()):
            X, Y = _truth(seed, steps)
            m = v.config.model
            xh = batch_filter(m.A, m.BBt, m.C, m.DDt, Y, theta=v.config.filter.theta,
                              Q=v.config.filter.Q, x0=v.config.filter.x0,
                              P0=v.config.filter.P0)
            errs.append(((X - xh) ** 2).sum(axis=1)[1:])
        assert total.bag == 'TOTAL' and total.steps == sum(s for _, s in SEEDS.values())
        assert total.cost == pytest.approx(np.concatenate(errs).mean(), rel=1e-11)


def test_a_broken_bag_is_a_row_the_others_are_scored_exit_1(campaign, tmp_path, capsys):
    root, cfg = campaign
    broken = tmp_path / 'broken'
    broken.mkdir()
    (broken / 'metadata.yaml').write_text((root / 'flight_a' / 'metadata.yaml').read_text())
    (broken / 'flight_a_0.mcap').write_bytes(b'not an mcap file at all')
    rc = main(['replay', str(root / 'flight_a'), str(broken), str(root / 'flight_b'),
               '--config', str(cfg), '--quiet'])
    out, err = capsys.readouterr()
    assert rc == 1
    assert f'1 of 3 bags failed: {broken}' in err
    rows = _rows(out)
    assert len(rows) == 1 + 3 + 1                   # header, three bags, the total
    assert str(broken) in rows[2] and 'Error' in rows[2]
    assert '1 bags with errors' in rows[-1]
    ok = replay(str(root / 'flight_b'), variants(FILTER), progress=False).results[0]
    assert f'{ok.cost:.6g}' in rows[3]


def test_two_dask_workers_give_the_in_process_rows(campaign, capsys):
    root, cfg = campaign
    args = ['replay', str(root), '--config', str(cfg), '--theta', '0,0.25,0.5', '--quiet']
    assert main(args) == 0
    local = capsys.readouterr().out
    assert main(args + ['--workers', '2']) == 0
    dask = capsys.readouterr().out
    assert 'LocalCluster (2 workers)' in dask.splitlines()[0]
    assert _rows(dask) == _rows(local) and len(_rows(local)) == 1 + 3 * 3 + 3


def test_output_needs_one_bag(campaign, capsys):
    root, cfg = campaign
    assert main(['replay', str(root), '--config', str(cfg), '--output', 'x']) == 2
    assert 'take one bag' in capsys.readouterr().err

"""``rs-bag replay``: run the estimator over a bag as fast as possible, write the estimates.

Two engines give the same estimates:

* ``step`` drives :class:`rs_estimator.pipeline.Pipeline` message by message, in the bag's
  order -- the node's own code path, so an estimate replayed here equals what the node
  publishes for the same messages (bit for bit against the core filters, see the tests).
* ``batch`` is for the long bags of θ tuning: when the configuration is a plain filter (no
  adaptation, gating or consistency action, one sensor, no control) and every measurement
  is one the pipeline accepts (finite, in range, header stamps > 0 and exactly one
  ``model.dt`` apart: no lost, late, off-grid or jittered samples -- else ``auto`` runs
  the step engine and ``--engine batch`` refuses, saying which), the
  Riccati recursion (2.15) does not depend on the data, so the gain sequence is computed once
  (:func:`rs_estimator.fast.gain_sequence`) and the state recursion (2.14) -- and for the
  risk-sensitive filter Banavar-Speyer's predictor (Remark 3) -- run as linear recursions
  over arrays. Results agree with ``step`` to ~1e-13 relative (the frozen steady gain).
  ``auto`` picks ``batch`` when it applies.

The output bag holds every input message unchanged plus, per filter, ``/<label>/state``,
``/<label>/prediction`` and ``/<label>/model`` (``sensor_msgs/JointState``, the layouts of
:mod:`msg_adapters.outputs`; in ``filter.mode`` mm ``/<label>/model`` carries the model
probabilities as the node's ``~/model`` does), stamped -- and logged -- at the grid time of
the step each estimate is of. The multiple-model mode runs on the step engine. Header
stamps, not the bag's order, decide the step (the pipeline's grid); a late message
re-filters as it does in the node. With ground truth in the bag (the
simulator's ``/ground_truth``), the measured cost W^m (2.7) and the output error are reported
per filter.
"""

from __future__ import annotations

import sys
import time
from dataclasses import dataclass, field
from typing import Dict, List, Optional, Sequence

import numpy as np

from rs_estimator.bag import cdr
from rs_estimator.bag.bag import BagReader, BagTopicError, BagWriter, decode_block_objects
from rs_estimator.bag.mcap_io import BagError
from rs_estimator.bag.msgdef import normalize_type
from rs_estimator.bag.record import stamp_columns
from rs_estimator.tuning import RUNTIME_SPECS

OUTPUT_TYPE = 'sensor_msgs/msg/JointState'
GROUND_TRUTH = '/ground_truth'


@dataclass
class Variant:
    """One filter run over the bag: a label (output namespace) and its configuration.

    ``node``: the estimator node whose recorded parameter changes (``/parameter_events``)
    this run follows, as the node did live; None for the ``--compare`` / ``--theta`` runs,
    which hold their own mode and θ."""

    label: str
    config: object
    node: Optional[str] = None


PARAMETER_EVENTS = '/parameter_events'
# rcl_interfaces/msg/ParameterType -> the ParameterValue field holding the value
_VALUE_FIELD = {1: 'bool_value', 2: 'integer_value', 3: 'double_value', 4: 'string_value',
                5: 'byte_array_value', 6: 'bool_array_value', 7: 'integer_array_value',
                8: 'double_array_value', 9: 'string_array_value'}


def parameter_changes(event, node: str) -> Dict[str, object]:
    """The run-time changes one rcl_interfaces/msg/ParameterEvent makes to ``node``'s
    estimator (new and changed parameters; others and other nodes' events give {})."""
    name = getattr(event, 'node', '')
    want = node if node.startswith('/') else '/' + node
    if name != want:
        return {}
    out = {}
    for p in list(event.new_parameters) + list(event.changed_parameters):
        if p.name not in RUNTIME_SPECS:     # what Pipeline.apply takes (the dynamic specs)
            continue
        f = _VALUE_FIELD.get(int(p.value.type))
        if f is None:
            continue
        v = getattr(p.value, f)
        out[p.name] = list(v) if f.endswith('_array_value') else v
    return out


@dataclass
class FilterResult:
    label: str
    mode: str
    theta: float
    stamps: np.ndarray
    x: np.ndarray
    P: np.ndarray
    x_pred: np.ndarray
    P_pred: np.ndarray
    A_hat: np.ndarray
    C_hat: np.ndarray
    y: np.ndarray
    diagnostics: Dict[str, object] = field(default_factory=dict)
    cost: Optional[float] = None
    output_error: Optional[float] = None
    probabilities: Optional[np.ndarray] = None    # (T, M) μ_k of the bank, NaN outside mm


def variants(config_path, compare: Optional[Sequence[str]] = None,
             thetas: Optional[Sequence[float]] = None, node_name: str = 'rs_estimator'
             ) -> List[Variant]:
    """The filters to run: the config as is, or one per ``--compare`` mode / ``--theta``."""
    from rs_estimator.config import load_config
    base = load_config(config_path, node_name)
    if not compare and not thetas:
        return [Variant(node_name, base, node=node_name)]
    out = []
    params = dict(base.params)
    for mode in compare or ():
        mode = mode.strip()
        out.append(Variant(mode, load_config({**params, 'filter.mode': mode}, node_name)))
    for th in thetas or ():
        th = float(th)
        mode = 'rs' if th > 0 else 'kf'
        label = f'theta_{th:g}'.replace('.', '_').replace('-', 'm')
        out.append(Variant(label, load_config({**params, 'filter.mode': mode,
                                               'filter.theta': th}, node_name)))
    return out


def check_topics(reader: BagReader, config) -> None:
    """Fail before any work if a configured topic is missing or has another type."""
    for mc in config.measurements:
        reader.require(mc.topic, mc.type)
    if config.control.enabled:
        reader.require(config.control.topic, config.control.type)


# ----------------------------------------------------------------------------- outputs

def output_columns(state_names, frame_id, stamps, x, P):
    from msg_adapters import matrix_names
    n = x.shape[1]
    cols = stamp_columns(np.asarray(stamps, dtype=np.int64), frame_id)
    cols['name'] = list(state_names) + matrix_names('P', n, n)
    cols['position'] = np.concatenate([x, P.reshape(P.shape[0], -1)], axis=1)
    return cols


def model_columns(frame_id, stamps, A, C, probabilities=None, models=()):
    """The ``~/model`` layout; with ``probabilities`` (T, M) the multiple-model one."""
    from msg_adapters import matrix_names, probability_names
    n = A.shape[-1]
    p = C.shape[-2]
    cols = stamp_columns(np.asarray(stamps, dtype=np.int64), frame_id)
    cols['name'] = matrix_names('A', n, n) + matrix_names('C', p, n)
    T = len(stamps)
    parts = [np.broadcast_to(A, (T, n, n)).reshape(T, -1),
             np.broadcast_to(C, (T, p, n)).reshape(T, -1)]
    if probabilities is not None:
        cols['name'] = cols['name'] + probability_names(models)
        parts.append(np.asarray(probabilities, dtype=float).reshape(T, -1))
    cols['position'] = np.concatenate(parts, axis=1)
    return cols


def _topics_for(label):
    return {k: f'/{label}/{k}' for k in ('state', 'prediction', 'model')}


# ----------------------------------------------------------------------------- batch engine

def batch_eligible(config) -> Optional[str]:
    """None if the batch engine applies to the config, else the reason it does not."""
    if config.filter.mode == 'mm':
        return 'filter.mode is mm (the bank runs on the step engine)'
    if config.adaptation.enabled:
        return 'adaptation is enabled'
    if config.gating.enabled:
        return 'gating is enabled'
    if config.consistency.action != 'none':
        return f'consistency.action is {config.consistency.action}'
    if len(config.measurements) != 1:
        return 'more than one sensor'
    return None


def _data_eligible(config, stamps: np.ndarray, Y: np.ndarray) -> Optional[str]:
    from rs_estimator.pipeline import MAX_ABS
    if Y.shape[0] == 0:
        return 'no measurements'
    if not np.all(np.isfinite(Y)):
        return 'non-finite measurements'
    if np.any(np.abs(Y) > MAX_ABS):
        return 'out-of-range measurements'
    if np.any(stamps <= 0):
        return 'zero stamps'
    if Y.shape[0] > 1 and np.any(np.diff(stamps) <= 0):
        return 'stamps do not increase'
    # The batch engine filters one full step per message; the pipeline places messages on
    # the model.dt grid. They agree only when every stamp is exactly the next grid time.
    dt_ns = config.time.dt_ns
    if np.any(stamps != stamps[0] + dt_ns * np.arange(stamps.shape[0], dtype=np.int64)):
        return ('stamps are not exactly one model.dt apart (lost, late, off-grid or jittered '
                'samples)')
    if np.any(stamps < config.time.min_stamp_ns):
        return 'stamps below time.min_stamp'
    return None


def _stamps_from(cols, log_time, config, type_name):
    from msg_adapters import has_header
    if has_header(type_name) and config.time.use_header_stamp:
        return cols['header.stamp.sec'].astype(np.int64) * 1_000_000_000 + \
            cols['header.stamp.nanosec'].astype(np.int64)
    return np.asarray(log_time, dtype=np.int64)


def _y_from(cols, mc) -> np.ndarray:
    from msg_adapters import parse_spec
    parts = []
    for text in mc.fields:
        s = parse_spec(text, mc.type, mc.topic)
        col = cols[s.path]
        if not s.is_array:
            parts.append(np.asarray(col, dtype=float).reshape(-1, 1))
        else:
            parts.append(np.asarray(col, dtype=float)[:, s.start:s.stop])
    return np.concatenate(parts, axis=1)


def _decode_topic(blk, names, spec, order, cfg0):
    """(stamps, y, bag order) of ``spec.topic``'s messages in one block, () when the block
    has none, or None when the array codec cannot decode them."""
    ids = [c for c, t in names.items() if t == spec.topic]
    idx = np.nonzero(np.isin(blk.channel, ids))[0]
    if not idx.shape[0]:
        return ()
    try:
        cols = cdr.decode_block(spec.type, blk, idx)
    except (cdr.Unsupported, cdr.CdrError):
        return None
    return (_stamps_from(cols, blk.log_time[idx], cfg0, spec.type), _y_from(cols, spec),
            order[idx])


def batch_filter_run(config, Y: np.ndarray, U_step: Optional[np.ndarray] = None):
    """(x, P, x_pred, P_pred, nis) of the pipeline's filter over Y (T, P), as arrays.

    ``U_step[k]`` is the input the pipeline holds at step k: applied by the step (k >= 1, via
    G) and used by the prediction x̂_k+1|k that step publishes. The filter is the library's
    vectorised run (:func:`rs_estimator.fast.run_record`, the same kernels as the step);
    only the input bookkeeping is the pipeline's own.
    """
    from rs_estimator import kernels
    from rs_estimator.fast import run_record
    fc = config.filter
    m = config.model
    theta = fc.theta if fc.mode == 'rs' else 0.0
    U = None
    if U_step is not None and m.G is not None:
        # run_record's step k applies U[k-1]: the pipeline's step k applies U_step[k]
        U = np.concatenate([U_step[1:], U_step[-1:]])
    run, last = run_record(m, Y, theta, fc.Q if theta else None, fc.x0, fc.P0, U)
    x_pred = run.prediction
    if U is not None:
        # the published prediction uses the input held at the step itself, U_step[k]
        x_pred = x_pred + (U_step - U) @ m.G.T
    P_next = np.concatenate([run.P_pred[1:],
                             kernels.time_update(last.P_prop, m.A, m.BBt)[None]])
    return run.x, run.P, x_pred, P_next, run.nis


# ----------------------------------------------------------------------------- driver

KEEP_BYTES = 256 << 20


class _Progress:
    def __init__(self, total: int, enabled: bool, stream=sys.stderr):
        self.total = max(int(total), 1)
        self.enabled = enabled and total >= 20000
        self.stream = stream
        self.last = 0.0
        self.t0 = time.monotonic()

    def update(self, done: int):
        if not self.enabled:
            return
        now = time.monotonic()
        if now - self.last < 0.2 and done < self.total:
            return
        self.last = now
        frac = min(done / self.total, 1.0)
        bar = '#' * int(30 * frac)
        rate = done / max(now - self.t0, 1e-9)
        self.stream.write(f'\r[{bar:<30}] {100 * frac:5.1f}% {done}/{self.total} '
                          f'{rate:,.0f} msg/s')
        self.stream.flush()

    def close(self):
        if self.enabled:
            self.stream.write('\n')
            self.stream.flush()


@dataclass
class ReplayResult:
    results: List[FilterResult]
    input_messages: int
    engine: str
    seconds: float
    error: Optional[BagError] = None
    truth_steps: int = 0
    truth_topic: Optional[str] = None
    warnings: List[str] = field(default_factory=list)


def _copy_block(writer: BagWriter, names, types, blk, topic_ids):
    for cid in np.flatnonzero(np.bincount(blk.channel)).tolist():
        idx = np.flatnonzero(blk.channel == cid)
        topic = names[cid]
        if topic not in topic_ids:
            continue
        out_cid = topic_ids[topic]
        ln = blk.length[idx]
        lengths = [int(ln[0])] if np.all(ln == ln[0]) else np.unique(ln).tolist()
        for L in lengths:
            sel = idx if len(lengths) == 1 else idx[ln == L]
            off = blk.offset[sel]
            step = int(off[1] - off[0]) if off.shape[0] > 1 else L
            if L and step >= L and np.all(np.diff(off) == step):    # evenly spaced: a view
                rows = np.lib.stride_tricks.as_strided(blk.buf[int(off[0]):],
                                                       shape=(off.shape[0], L),
                                                       strides=(step, 1), writeable=False)
            else:
                rows = blk.buf[off[:, None] + np.arange(L)] if L else \
                    np.zeros((sel.shape[0], 0), np.uint8)
            writer.mcap.write_block(out_cid, blk.log_time[sel], rows,
                                    publish_time=blk.publish_time[sel])


def replay(bag_path: str, variants_: List[Variant], output: Optional[str] = None,
           engine: str = 'auto', progress: bool = True, truth_topic: Optional[str] = None,
           overwrite: bool = False, parameter_events: bool = True) -> ReplayResult:
    """Replay the bag through every variant in one pass over the data; see the module doc.

    ``parameter_events``: apply the node's recorded parameter changes (θ, mode, Q, model)
    at their places in the bag, through :meth:`Pipeline.apply` as the node did (step
    engine); False replays the configuration as given."""
    if engine not in ('auto', 'step', 'batch'):
        raise ValueError(f"engine must be auto, step or batch, got {engine!r}")
    t0 = time.monotonic()
    reader = BagReader(bag_path)
    for v in variants_:
        check_topics(reader, v.config)
    cfg0 = variants_[0].config
    topics_info = reader.topics()
    total = sum(t.count for t in topics_info.values())
    want_engine = engine
    reasons = [batch_eligible(v.config) for v in variants_]
    follow = parameter_events and any(v.node for v in variants_) and \
        topics_info.get(PARAMETER_EVENTS) is not None and \
        topics_info[PARAMETER_EVENTS].count > 0
    if follow:
        reasons.append('the bag records parameter changes (--ignore-parameter-events)')
    if engine == 'batch' and any(reasons):
        raise ValueError(f'the batch engine does not apply: {next(r for r in reasons if r)}')
    if engine == 'auto':
        want_engine = 'batch' if not any(reasons) else 'step'
    if truth_topic is None:      # /ground_truth, or the simulator's <ns>/ground_truth
        cands = [t for t, i in topics_info.items() if t.endswith('ground_truth') and
                 i.type == 'sensor_msgs/msg/JointState']
        truth_topic = GROUND_TRUTH if GROUND_TRUTH in cands or not cands else cands[0]
    has_truth = truth_topic in topics_info
    writer = None
    warnings: List[str] = []
    topic_ids: Dict[str, int] = {}
    if output:
        writer, topic_ids = _open_output(reader, topics_info, variants_, output, overwrite)
    try:
        result = None
        if want_engine == 'batch':
            result = _run_batch(reader, variants_, writer, topic_ids, truth_topic, has_truth,
                                total, progress)
            if isinstance(result, str):   # the data disqualified it: the step engine is exact
                if engine == 'batch':
                    raise ValueError(f'the batch engine does not apply: {result}')
                if writer is not None:
                    writer.discard()
                    writer, topic_ids = _open_output(reader, topics_info, variants_, output,
                                                     overwrite)
                want_engine = 'step'
        if want_engine == 'step':
            result = _run_step(reader, variants_, writer, topic_ids, truth_topic, has_truth,
                               total, progress, follow, warnings)
        results, n_in, truth, error = result
        if writer is not None:
            writer.close()
    except BaseException:
        if writer is not None:
            writer.discard()     # nothing half-written is left behind
        raise
    steps = 0
    if truth is not None:
        steps = _score(results, truth, cfg0)
    return ReplayResult(results, n_in, want_engine, time.monotonic() - t0, error, steps,
                        truth_topic if has_truth else None, list(reader.warnings) + warnings)


def _open_output(reader, topics_info, variants_, output, overwrite):
    """The output bag: every CDR message topic of the input with its recorded schema and
    channel metadata (offered QoS, type hash), then each filter's estimate topics."""
    writer = BagWriter(output, overwrite=overwrite)
    topic_ids: Dict[str, int] = {}
    # A live recording holds the node's own estimates on these topics: the replay's replace
    # them (copied, both would share one channel, the node's logged after the replay's).
    estimates = {t for v in variants_ for t in _topics_for(v.label).values()}
    try:
        for t in topics_info.values():
            if t.readable and t.name not in estimates:
                topic_ids[t.name] = writer.add_topic(
                    t.name, t.type, schema=reader.schema_of(t.name),
                    metadata=reader.channel_metadata(t.name))
        for v in variants_:
            for t in _topics_for(v.label).values():
                writer.add_topic(t, OUTPUT_TYPE)
    except BaseException:
        writer.discard()
        raise
    return writer, topic_ids


def _truth_from(names, types, blk, truth_topic, store):
    ids = [c for c, t in names.items() if t == truth_topic]
    if not ids:
        return
    idx = np.nonzero(np.isin(blk.channel, ids))[0]
    if idx.shape[0] == 0:
        return
    try:
        cols = cdr.decode_block(types[ids[0]], blk, idx)
        st = cols['header.stamp.sec'].astype(np.int64) * 1_000_000_000 + \
            cols['header.stamp.nanosec'].astype(np.int64)
        store.append((st, np.asarray(cols['position'], dtype=float)))
    except (cdr.Unsupported, cdr.CdrError, KeyError):
        pass


def _run_batch(reader, variants_, writer, topic_ids, truth_topic, has_truth, total, progress):
    cfg0 = variants_[0].config
    mc = cfg0.measurements[0]
    cc = cfg0.control
    Ys, Ss, Qs, truth_parts = [], [], [], []
    Us, USs, UQs = [], [], []
    error = None
    n_in = 0
    bar = _Progress(total, progress)
    from rs_estimator.bag.msgdef import schema_matches
    checked = False
    wanted = [(mc.type, mc.fields)] + ([(cc.type, cc.fields)] if cc.enabled else [])
    # With an output bag, the blocks read here are kept for the second pass (which copies
    # them beside the estimates) unless they pass KEEP_BYTES: then it reads the bag again.
    kept = [] if writer is not None else None
    kept_bytes = 0
    try:
        for names, types, blk in reader.blocks():
            n_in += len(blk)
            if kept is not None:
                kept_bytes += blk.buf.nbytes
                kept.append((names, types, blk))
                if kept_bytes > KEEP_BYTES:
                    kept = None
            if not checked:
                texts = reader._schema_texts()
                for t, _ in wanted:
                    text = texts.get(normalize_type(t))
                    if text is not None and not schema_matches(t, text.decode('utf-8',
                                                                              'replace')):
                        # the bag's definition differs: decode it generically
                        return f'the bag\'s definition of {t} differs from ours'
                checked = True
            # the bag order of every message, to find the input each step holds
            order = n_in - len(blk) + np.arange(len(blk))
            topics = [(mc, (Ss, Ys, Qs))]
            if cc.enabled:
                topics.append((cc, (USs, Us, UQs)))
            for spec, outs in topics:
                part = _decode_topic(blk, names, spec, order, cfg0)
                if part is None:
                    # a type the array codec cannot take: decode generically
                    return f'the array codec cannot decode {spec.type}'
                for out, value in zip(outs, part):
                    out.append(value)
            if has_truth:
                _truth_from(names, types, blk, truth_topic, truth_parts)
            bar.update(n_in // 2)
    except BagError as exc:
        error = exc
    stamps = np.concatenate(Ss) if Ss else np.zeros(0, np.int64)
    Y = np.concatenate(Ys) if Ys else np.zeros((0, cfg0.model.n_outputs))
    if Y.shape[1:] != (cfg0.model.n_outputs,):
        return f'the measurements give {Y.shape[1:]} values, the model has P=' \
            f'{cfg0.model.n_outputs}'
    why = _data_eligible(cfg0, stamps, Y)
    if why is not None:
        return why
    U_step = None
    if cc.enabled:
        U_step = _inputs_at_steps(cfg0, np.concatenate(Qs) if Qs else np.zeros(0, np.int64),
                                  stamps, Us, USs, UQs)
        if U_step is None:
            return 'a control message the pipeline would reject'
    results = []
    for v in variants_:
        c = v.config
        x, P, x_pred, P_pred, nis = batch_filter_run(c, Y, U_step)
        results.append(FilterResult(
            v.label, c.filter.mode, float(c.filter.theta if c.filter.mode == 'rs' else 0.0),
            stamps, x, P, x_pred, P_pred, c.model.A, c.model.C, Y,
            diagnostics={'steps': int(Y.shape[0]), 'rejected_total': 0,
                         'nis_mean': float(np.mean(nis)) if nis.size else None,
                         'state_names': list(c.state_names),
                         'frame_id': c.output.frame_id}))
    if writer is not None:
        _write_outputs_interleaved(reader, writer, topic_ids, results, error, bar, n_in, kept)
    bar.close()
    truth = _join_truth(truth_parts) if has_truth else None
    return results, n_in, truth, error


def _inputs_at_steps(config, meas_order, stamps, Us, USs, UQs) -> Optional[np.ndarray]:
    """The input the pipeline holds at each step: the latest control message before the
    measurement in bag order, zero before the first one or when older than control.timeout;
    None if a control message is one the pipeline would reject (the step engine then runs)."""
    from rs_estimator.pipeline import MAX_ABS
    nu = config.model.n_inputs
    T = stamps.shape[0]
    if not Us:
        return np.zeros((T, nu))
    U = np.concatenate(Us)
    ust = np.concatenate(USs)
    uq = np.concatenate(UQs)
    if U.shape[1] != nu or not np.all(np.isfinite(U)) or np.any(np.abs(U) > MAX_ABS) or \
            np.any(ust <= 0) or (ust.shape[0] > 1 and np.any(np.diff(ust) < 0)):
        return None
    j = np.searchsorted(uq, meas_order) - 1
    out = np.zeros((T, nu))
    have = j >= 0
    out[have] = U[j[have]]
    timeout = config.control.timeout_ns
    if timeout:
        stale = have & (stamps - ust[np.maximum(j, 0)] > timeout)
        out[stale] = 0.0
    return out


def _write_outputs_interleaved(reader, writer, topic_ids, results, error, bar, n_in,
                               kept=None):
    """Second pass: each input chunk with the estimates stamped inside its time span."""
    pos = [0] * len(results)
    done = 0
    try:
        for names, types, blk in (kept if kept is not None else reader.blocks()):
            _copy_block(writer, names, types, blk, topic_ids)
            t_hi = int(blk.log_time.max())
            for i, r in enumerate(results):
                j = int(np.searchsorted(r.stamps, t_hi, side='right'))
                if j > pos[i]:
                    _write_result_slice(writer, r, pos[i], j)
                    pos[i] = j
            writer.flush()
            done += len(blk)
            bar.update(n_in // 2 + done // 2)
    except BagError:
        pass
    for i, r in enumerate(results):
        if pos[i] < r.stamps.shape[0]:
            _write_result_slice(writer, r, pos[i], r.stamps.shape[0])
    writer.flush()


def _write_result_slice(writer, r: FilterResult, a: int, b: int):
    cfg_frame = r.diagnostics['frame_id']
    st = r.stamps[a:b]
    t = _topics_for(r.label)
    names = r.diagnostics.get('state_names')
    writer.write_columns(t['state'], st, output_columns(names, cfg_frame, st, r.x[a:b],
                                                        r.P[a:b]))
    writer.write_columns(t['prediction'], st, output_columns(names, cfg_frame, st,
                                                             r.x_pred[a:b], r.P_pred[a:b]))
    A = r.A_hat if r.A_hat.ndim == 2 else r.A_hat[a:b]
    C = r.C_hat if r.C_hat.ndim == 2 else r.C_hat[a:b]
    writer.write_columns(t['model'], st, model_columns(cfg_frame, st, A, C))


def _recorded_changes(reader, variants_):
    """[(publish time, log time, {variant index: changes})] of the bag's /parameter_events
    for the variants that follow a node, in time order. The publish time (the sender's
    source timestamp, which rosbag2 and ``record live`` record) orders them against the
    measurements as the node saw them; a bag without one falls back to log times."""
    out = []
    try:
        for names, types, blk in reader.blocks([PARAMETER_EVENTS]):
            objs = decode_block_objects(types, blk, reader._schema_texts())
            for o, lt, pt in zip(objs, blk.log_time.tolist(), blk.publish_time.tolist()):
                per = {i: ch for i, v in enumerate(variants_) if v.node
                       for ch in [parameter_changes(o, v.node)] if ch}
                if per:
                    out.append((pt or lt, lt, per))
    except BagError:
        pass               # the main pass reports the damage
    out.sort(key=lambda e: (e[0], e[1]))
    return out


def _apply_recorded(event, variants_, pipes, warnings, error_type):
    """One recorded change, through each following pipeline's own parameter API."""
    for i, changes in event[2].items():
        try:
            pipes[i].apply(changes)
        except error_type as exc:
            warnings.append(f'recorded parameter change at {event[1]} ns not applied to '
                            f'{variants_[i].label}: {exc}')


def _run_step(reader, variants_, writer, topic_ids, truth_topic, has_truth, total, progress,
              follow=False, warnings=None):
    from rs_estimator.config import ConfigError
    from rs_estimator.pipeline import Pipeline
    pipes = [Pipeline(v.config) for v in variants_]
    sensors = {mc.topic for mc in variants_[0].config.measurements}
    control = variants_[0].config.control.topic if variants_[0].config.control.enabled \
        else None
    wanted = sensors | ({control} if control else set())
    warnings = [] if warnings is None else warnings
    events = _recorded_changes(reader, variants_) if follow else []
    ev = 0
    acc = [[] for _ in variants_]
    truth_parts = []
    error = None
    n_in = 0
    bar = _Progress(total, progress)
    schemas = None
    try:
        for names, types, blk in reader.blocks():
            n_in += len(blk)
            ids = [c for c, t in names.items() if t in wanted]
            idx = np.nonzero(np.isin(blk.channel, ids))[0]
            new = [[] for _ in variants_]
            if idx.shape[0]:
                if schemas is None:
                    schemas = reader._schema_texts()
                sub = blk.select(idx)
                objs = decode_block_objects(types, sub, schemas)
                chans = sub.channel.tolist()
                lts = sub.log_time.tolist()
                pts = sub.publish_time.tolist()
                for o, c, lt, pt in zip(objs, chans, lts, pts):
                    topic = names[c]
                    t = pt or lt
                    while ev < len(events) and events[ev][0] < t:
                        _apply_recorded(events[ev], variants_, pipes, warnings, ConfigError)
                        ev += 1
                    for i, p in enumerate(pipes):
                        if topic == control:
                            p.on_control(topic, o, lt)
                        else:
                            new[i].extend(p.on_measurement(topic, o, lt))
            if has_truth:
                _truth_from(names, types, blk, truth_topic, truth_parts)
            if writer is not None:
                _copy_block(writer, names, types, blk, topic_ids)
                for i, v in enumerate(variants_):
                    if new[i]:
                        _write_estimates(writer, v, new[i])
                writer.flush()
            for i in range(len(variants_)):
                acc[i].extend(new[i])
            bar.update(n_in)
    except BagError as exc:
        error = exc
    bar.close()
    results = []
    for v, p, ests in zip(variants_, pipes, acc):
        results.append(_result_from_estimates(v, ests, p.diagnostics()))
    truth = _join_truth(truth_parts) if has_truth else None
    return results, n_in, truth, error


def _stack(ests, name, shape):
    if not ests:
        return np.zeros((0,) + shape)
    return np.stack([getattr(e, name) for e in ests])


def _full_y(ests, p: int) -> np.ndarray:
    """y_k of every estimate, NaN in the rows its step had no sample for."""
    Y = np.full((len(ests), p), np.nan)
    for i, e in enumerate(ests):
        if e.y is not None:
            Y[i, slice(None) if e.rows is None else list(e.rows)] = e.y
    return Y


def _result_from_estimates(v: Variant, ests, diag) -> FilterResult:
    c = v.config
    n, p = c.model.n_states, c.model.n_outputs
    r = FilterResult(
        v.label, c.filter.mode, float(c.filter.theta if c.filter.mode == 'rs' else 0.0),
        np.array([e.stamp_ns for e in ests], dtype=np.int64),
        _stack(ests, 'x', (n,)), _stack(ests, 'P', (n, n)), _stack(ests, 'x_pred', (n,)),
        _stack(ests, 'P_pred', (n, n)), _stack(ests, 'A_hat', (n, n)),
        _stack(ests, 'C_hat', (p, n)), _full_y(ests, p), diagnostics=dict(diag))
    if c.mm is not None:
        r.probabilities = np.full((len(ests), len(c.mm.names)), np.nan)
        for i, e in enumerate(ests):
            if e.probabilities is not None:
                r.probabilities[i] = e.probabilities
    r.diagnostics['state_names'] = list(c.state_names)
    r.diagnostics['frame_id'] = c.output.frame_id
    return r


def _write_estimates(writer, v: Variant, ests):
    c = v.config
    st = np.array([e.stamp_ns for e in ests], dtype=np.int64)
    t = _topics_for(v.label)
    frame = c.output.frame_id
    x = np.stack([e.x for e in ests])
    P = np.stack([e.P for e in ests])
    writer.write_columns(t['state'], st, output_columns(c.state_names, frame, st, x, P))
    writer.write_columns(t['prediction'], st, output_columns(
        c.state_names, frame, st, np.stack([e.x_pred for e in ests]),
        np.stack([e.P_pred for e in ests])))
    # one block per run of estimates with the same ~/model layout (a mode switch changes it)
    lo = 0
    while lo < len(ests):
        mm = ests[lo].probabilities is not None
        hi = lo + 1
        while hi < len(ests) and (ests[hi].probabilities is not None) == mm:
            hi += 1
        part = ests[lo:hi]
        writer.write_columns(t['model'], st[lo:hi], model_columns(
            frame, st[lo:hi], np.stack([e.A_hat for e in part]),
            np.stack([e.C_hat for e in part]),
            np.stack([e.probabilities for e in part]) if mm else None,
            c.mm.names if mm else ()))
        lo = hi


def _join_truth(parts):
    if not parts:
        return None
    st = np.concatenate([p[0] for p in parts])
    X = np.concatenate([p[1] for p in parts])
    return st, X


def _score(results: List[FilterResult], truth, config) -> int:
    """W^m (2.7) and output error per filter over the steps that have a true state."""
    from rs_estimator.metrics import measured_cost, output_error
    st_true, X_true = truth
    order = np.argsort(st_true, kind='stable')
    st_true, X_true = st_true[order], X_true[order]
    steps = 0
    for r in results:
        pos = np.searchsorted(st_true, r.stamps)
        pos = np.minimum(pos, max(st_true.shape[0] - 1, 0))
        ok = st_true[pos] == r.stamps if st_true.shape[0] else np.zeros(0, bool)
        if np.count_nonzero(ok) < 2 or X_true.shape[1] != r.x.shape[1]:
            continue
        x_true = X_true[pos[ok]]
        r.cost = measured_cost(x_true, r.x[ok])
        r.output_error = output_error(r.y[ok], r.x[ok], config.model.C)
        steps = int(np.count_nonzero(ok))
    return steps


def format_report(res: ReplayResult) -> str:
    lines = [f'replayed {res.input_messages} messages in {res.seconds:.3f} s '
             f'({res.input_messages / max(res.seconds, 1e-9):,.0f} msg/s, engine {res.engine})']
    head = f'{"filter":<16} {"mode":<4} {"theta":>10} {"steps":>8} {"W^m (2.7)":>14} ' \
           f'{"output err":>14} {"rejected":>8}'
    lines.append(head)
    for r in res.results:
        lines.append(
            f'{r.label:<16} {r.mode:<4} {r.theta:>10.4g} {r.stamps.shape[0]:>8d} '
            f'{"-" if r.cost is None else format(r.cost, ".6g"):>14} '
            f'{"-" if r.output_error is None else format(r.output_error, ".6g"):>14} '
            f'{r.diagnostics.get("rejected_total", 0):>8}')
    if res.truth_steps == 0:
        lines.append('(no ground truth in the bag: W^m not computed)')
    if res.error is not None:
        lines.append(f'ERROR: {res.error}')
    return '\n'.join(lines)


__all__ = ['BagTopicError', 'FilterResult', 'ReplayResult', 'Variant', 'batch_eligible',
           'batch_filter_run', 'format_report', 'replay', 'variants']

"""Where the chunks of a Monte Carlo sweep or a fleet of bags run: in process, or on Dask.

One seam for every batch job of the package (:func:`rs_estimator.montecarlo.run_sweep`,
``rs-tune``, ``rs-experiment example1``, ``example2`` and ``damage`` (by seed ranges,
:func:`map_seed_chunks`), ``rs-bag replay`` of many bags): the job cuts its
work into independent chunks and hands them to an :class:`Executor`, which yields each
chunk's result, or the exception it raised, as the chunk completes. The job merges the
results itself, in an order that does not depend on completion (the Monte Carlo statistics
are exact integer sums), so the answer is the same whatever runs the chunks.

* :class:`InProcessExecutor` (the default): the chunks run one after the other in this
  process. No dependency beyond numpy.
* :class:`DaskExecutor`: ``workers=N`` starts a ``dask.distributed`` LocalCluster of N
  single-threaded worker processes on this machine; ``scheduler=ADDRESS`` (or the
  ``DASK_SCHEDULER_ADDRESS`` environment variable) connects to an existing cluster -- one
  started by ``dask-jobqueue`` on SLURM/PBS, or ``dask scheduler`` / ``dask worker`` by hand.
  The workers must be able to import rs_estimator (same version) and, for bags, read the
  paths. The data every chunk needs (models, gain sequences) is one task whose result the
  workers share; a chunk's own arguments are a few integers. A worker that dies mid-chunk
  is replaced and its chunks re-run by Dask (the scheduler gives up on a chunk after
  ``distributed.scheduler.allowed-failures`` deaths, reported here as that chunk's failure).

Dask is the optional extra ``rs_estimator[dask]``; importing this module does not import it.
"""

from __future__ import annotations

import os
from typing import Any, Callable, Iterable, Iterator, List, Optional, Tuple

from rs_estimator.errors import RsEstimatorError

SCHEDULER_ENV = 'DASK_SCHEDULER_ADDRESS'
_NOTHING = object()


class ExecutorError(RsEstimatorError, ValueError):
    """The executor cannot be set up (bad worker count, no Dask, unreachable scheduler)."""


class ChunkError(ExecutorError):
    """Chunks of a job raised: ``failures`` lists (what the chunk covered, the exception);
    ``partial`` is what the finished chunks give (None if none finished)."""

    def __init__(self, failures, total: int, partial=None, what: str = 'chunks'):
        self.failures = list(failures)
        self.partial = partial
        self.total = total
        parts = '; '.join(f'{label}: {type(exc).__name__}: {exc}'
                          for label, exc in self.failures[:5])
        more = f' (and {len(self.failures) - 5} more)' if len(self.failures) > 5 else ''
        super().__init__(f'{len(self.failures)} of {total} {what} failed: {parts}{more}')


class Executor:
    """Runs ``fn(shared, item)`` (or ``fn(item)``) for every item; see the module doc."""

    workers = 1
    name = 'executor'

    def map_unordered(self, fn: Callable, items: Iterable, shared: Any = _NOTHING
                      ) -> Iterator[Tuple[int, Any, Optional[BaseException]]]:
        """Yield ``(index, result, None)`` or ``(index, None, exception)`` per item, as each
        completes; every item is yielded once."""
        raise NotImplementedError

    def close(self):
        pass

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
        return False


def _identity(x):
    return x


def _call(fn, shared, item):
    return fn(item) if shared is _NOTHING else fn(shared, item)


def _call_shared(fn, shared, item):
    return fn(shared, item)


def _call_one(fn, item):
    return fn(item)


class InProcessExecutor(Executor):
    """The chunks one after the other in this process; an exception fails only its chunk."""

    name = 'in-process'

    def map_unordered(self, fn, items, shared=_NOTHING):
        for i, item in enumerate(items):
            try:
                result = _call(fn, shared, item)
            except Exception as exc:           # reported per chunk; the others still run
                yield i, None, exc
            else:
                yield i, result, None


class DaskExecutor(Executor):
    """Chunks as tasks on a ``dask.distributed`` cluster (a LocalCluster or a scheduler)."""

    def __init__(self, workers: Optional[int] = None, scheduler: Optional[str] = None,
                 client=None, timeout: float = 60.0):
        try:
            import distributed
        except ImportError as exc:
            raise ExecutorError('--workers/--scheduler need Dask: pip install '
                                f'"rs_estimator[dask]" ({exc})') from exc
        self._cluster = None
        self._own_client = client is None
        if client is not None:
            self.client = client
        elif scheduler:
            try:
                self.client = distributed.Client(scheduler, timeout=timeout)
            except (OSError, TimeoutError) as exc:
                raise ExecutorError(f'cannot reach the Dask scheduler {scheduler!r}: '
                                    f'{exc}') from exc
        else:
            if workers is None or int(workers) < 1:
                raise ExecutorError(f'workers must be >= 1, got {workers!r}')
            import logging
            # One thread per worker process: the chunks are numpy loops holding the GIL
            # between small calls, so threads would only contend; Dask's nanny already
            # pins OPENBLAS/OMP/MKL to one thread in each worker. A failed chunk is
            # reported once by the job, not by the workers' loggers as well.
            self._cluster = distributed.LocalCluster(
                n_workers=int(workers), threads_per_worker=1, processes=True,
                dashboard_address=None, silence_logs=logging.CRITICAL)
            self.client = distributed.Client(self._cluster, timeout=timeout)
            self.client.wait_for_workers(int(workers), timeout=timeout)
        self.workers = max(1, self._n_workers())
        self.name = (f'dask LocalCluster ({self.workers} workers)' if self._cluster is not None
                     else f'dask {self.client.scheduler.address}')

    def _n_workers(self) -> int:
        try:
            return sum(w.get('nthreads', 1) for w in
                       self.client.scheduler_info()['workers'].values())
        except Exception:                        # an info call must not fail a sweep
            return 1

    def map_unordered(self, fn, items, shared=_NOTHING):
        from distributed import as_completed
        items = list(items)
        # pure=False: a chunk re-submitted by another sweep is computed again, not shared
        if shared is _NOTHING:
            futures = [self.client.submit(_call_one, fn, item, pure=False) for item in items]
        else:
            # a task, not scattered data: if every worker holding it dies, the scheduler
            # computes it again from the task instead of failing the chunks that need it
            data = self.client.submit(_identity, shared, pure=False)
            futures = [self.client.submit(_call_shared, fn, data, item, pure=False)
                       for item in items]
        index = {f.key: i for i, f in enumerate(futures)}
        try:
            for fut in as_completed(futures):
                i = index[fut.key]
                if fut.status == 'finished':
                    yield i, fut.result(), None
                else:
                    yield i, None, fut.exception()
                fut.release()
        finally:
            for fut in futures:                  # a consumer that stops early frees the rest
                fut.cancel()

    def close(self):
        if self._own_client:
            self.client.close()
        if self._cluster is not None:
            self._cluster.close()


def make_executor(workers: Optional[int] = None, scheduler: Optional[str] = None
                  ) -> Executor:
    """The executor of the command-line options: ``--scheduler`` (or DASK_SCHEDULER_ADDRESS)
    wins, then ``--workers N``; neither: in process."""
    scheduler = scheduler or os.environ.get(SCHEDULER_ENV) or None
    if workers is not None and scheduler:
        raise ExecutorError(f'give --workers or a scheduler, not both (workers={workers}, '
                            f'scheduler={scheduler!r})')
    if scheduler:
        return DaskExecutor(scheduler=scheduler)
    if workers is not None:
        return DaskExecutor(workers=workers)
    return InProcessExecutor()


def add_arguments(parser) -> None:
    """``--workers N`` and ``--scheduler ADDRESS`` on a command's parser."""
    parser.add_argument('--workers', type=_workers, metavar='N',
                        help='run the chunks on a local Dask cluster of N worker processes')
    parser.add_argument('--scheduler', metavar='ADDRESS',
                        help='run the chunks on an existing Dask cluster (default: '
                             f'${SCHEDULER_ENV} if set, else in process)')


def _workers(text: str) -> int:
    import argparse
    try:
        n = int(text)
    except ValueError:
        n = 0
    if n < 1:
        raise argparse.ArgumentTypeError(f'--workers must be an integer >= 1, got {text!r}')
    return n


def chunk_ranges(n: int, size: int) -> List[Tuple[int, int]]:
    """[lo, hi) ranges of at most ``size`` items covering 0..n."""
    size = max(1, int(size))
    return [(lo, min(n, lo + size)) for lo in range(0, n, size)]


def default_chunk_seeds(n: int, minimum: int = 16) -> int:
    """Seeds per chunk of an experiment: n / 8 (so that a few workers all get some), at least
    ``minimum`` (the batched filters amortise their per-step calls over the seeds), at most n.
    From n alone, never from the executor: the same chunks in process and on any cluster."""
    return max(1, min(int(n), max(int(minimum), -(-int(n) // 8))))


def map_seed_chunks(executor: Executor, fn: Callable, shared: Any, n: int, chunk: int,
                    seed_base: int = 0, progress: Optional[Callable[[int, int], None]] = None,
                    what: str = 'chunks'):
    """Per-seed arrays of ``fn(shared, (lo, hi))`` over seeds lo..hi-1 of 0..n, in seed order.

    ``fn`` returns a mapping name -> array whose first axis is the chunk's seeds (each seed's
    values computed from that seed alone); the chunks run on ``executor`` in any order and
    are joined here by seed range, so every array equals the one of a single chunk of all
    the seeds whatever the chunking and the workers, and reductions over seeds taken after
    this call cannot change either. A chunk that raises is :class:`ChunkError` naming its
    seeds (seed_base + lo .. seed_base + hi - 1) after all chunks were tried; its
    ``partial`` is the finished chunks' arrays by range."""
    ranges = chunk_ranges(int(n), chunk)
    parts, failures = {}, []
    for done, (i, res, exc) in enumerate(executor.map_unordered(fn, ranges, shared=shared),
                                         1):
        if exc is None:
            parts[i] = res
        else:
            lo, hi = ranges[i]
            failures.append((lo, f'seeds {seed_base + lo}..{seed_base + hi - 1}', exc))
        if progress is not None:
            progress(done, len(ranges))
    if failures:
        failures.sort(key=lambda f: f[0])
        raise ChunkError([f[1:] for f in failures], len(ranges),
                         partial={ranges[i]: parts[i] for i in sorted(parts)} or None,
                         what=what)
    import numpy as np
    if not ranges:
        return {}
    return {k: np.concatenate([parts[i][k] for i in range(len(ranges))])
            for k in parts[0]}


__all__ = ['ChunkError', 'DaskExecutor', 'Executor', 'ExecutorError', 'InProcessExecutor',
           'SCHEDULER_ENV', 'add_arguments', 'chunk_ranges', 'default_chunk_seeds',
           'make_executor', 'map_seed_chunks']

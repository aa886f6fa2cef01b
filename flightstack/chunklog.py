"""Telemetry held in memory in bounded size (no I/O here: the sink does it).

A process core (the firmware's, the SITL world's) fills a dict of preallocated arrays, one row
per logged sample. With a sink attached (a :class:`flightstack.record.RecordWriter` or anything
with ``append(log, n)``), only ``chunk`` rows are kept: each full chunk, and the rest on
:meth:`ChunkedLog.flush_log`, is handed to the sink, so memory stays O(1) in the flight's length.

The same holds for what a process reports at its end rather than records: an event log keeps
its first and last events and exact counts (:class:`BoundedEvents`), the loop's timing keeps
counts and fixed-size histograms (:class:`LoopTiming`).
"""

from __future__ import annotations

import math
from collections import deque

import numpy as np


class ChunkedLog:
    """Mixin: ``self.log`` (dict of arrays, rows = samples), ``self.n_logged``, ``self.sink``.

    The owner writes row ``self.n_logged`` between :meth:`make_room` and :meth:`row_logged`
    (which counts it)."""

    sink = None
    _chunk_limit = 0
    _deferred = False

    def attach_sink(self, sink, chunk: int, *, first: int | None = None,
                    deferred: bool = False) -> None:
        """Keep only ``chunk`` samples in memory and hand every full chunk to ``sink.append(log,
        n)`` (a :class:`flightstack.record.RecordWriter`); :meth:`flush_log` hands the rest.

        ``first``: the first chunk's size (1..``chunk``, default ``chunk``). Processes that log
        in step with each other (the SITL and the vehicles of one `run`) give theirs different
        sizes, so that their chunks are written at different steps, not all at once.
        ``deferred``: the row that fills a chunk does not write it; :meth:`flush_if_due` does
        (the owner calls it when it has the time: a vehicle after its answer is sent, the SITL
        while the vehicles compute), at the latest the next row's :meth:`make_room`.
        """
        if first is not None and not 1 <= first <= chunk:
            raise ValueError(f"first chunk of {first} samples: must be in 1..{chunk}")
        self.log = {k: np.zeros((chunk, *v.shape[1:])) for k, v in self.log.items()}
        self.n_logged = 0
        self.sink = sink
        self._chunk_limit = chunk if first is None else int(first)
        self._deferred = bool(deferred)

    @property
    def flush_due(self) -> bool:
        """True when the chunk held in memory is full and not yet handed to the sink."""
        return self.sink is not None and self.n_logged >= self._chunk_limit

    def make_room(self) -> None:
        """Before a row is written: hand a full chunk whose write was deferred to the sink."""
        if self._deferred and self.flush_due:
            self.flush_log()

    def row_logged(self) -> None:
        """After a row is written: count it; hand the chunk it fills to the sink unless
        deferred."""
        self.n_logged += 1
        if not self._deferred and self.flush_due:
            self.flush_log()

    def flush_if_due(self) -> None:
        """Hand the chunk to the sink if it is full (a deferred write's moment)."""
        if self.flush_due:
            self.flush_log()

    def flush_log(self) -> None:
        """Hand the samples held in memory to the sink (no-op without one)."""
        if self.sink is not None and self.n_logged:
            n, self.n_logged = self.n_logged, 0
            self._chunk_limit = len(next(iter(self.log.values())))
            self.sink.append(self.log, n)


class BoundedEvents:
    """An event log of bounded size: the first ``keep`` events, the last ``keep`` (a ring), an
    exact count per kind and how many were dropped in between.

    A flood (a ground station sending 20,000 refused PARAM_SETs, a link flapping all flight)
    keeps at most ``2 * keep`` entries in memory. Iterating gives the kept events in order
    (the first ones, then the last ones); ``len`` is the number kept, :attr:`total` the number
    logged; :meth:`summary` the counters for a process's ``.json``.
    """

    def __init__(self, keep: int = 100) -> None:
        if keep < 1:
            raise ValueError(f"keep must be >= 1, not {keep}")
        self.keep = keep
        self.first: list = []
        self.last: deque = deque(maxlen=keep)
        self.total = 0
        self.by_kind: dict[str, int] = {}

    def append(self, event, kind: str = "event") -> None:
        """Log ``event`` (any value) under ``kind``."""
        self.total += 1
        self.by_kind[kind] = self.by_kind.get(kind, 0) + 1
        if len(self.first) < self.keep:
            self.first.append(event)
        else:
            self.last.append(event)

    @property
    def dropped(self) -> int:
        """Events logged but no longer held (between the first and the last ``keep``)."""
        return self.total - len(self.first) - len(self.last)

    def __len__(self) -> int:
        return len(self.first) + len(self.last)

    def __iter__(self):
        yield from self.first
        yield from self.last

    def __eq__(self, other) -> bool:
        """Equal to a list (or another log) holding the same kept events in order."""
        if isinstance(other, BoundedEvents | list | tuple):
            return list(self) == list(other)
        return NotImplemented

    def summary(self) -> dict:
        """``{"total", "kept", "dropped", "by_kind"}`` (exact counts)."""
        return {"total": self.total, "kept": len(self), "dropped": self.dropped,
                "by_kind": dict(self.by_kind)}


#: :class:`DurationHistogram` bins: 1 us wide below `FINE_LIMIT_S`, then each 0.1 % wider
FINE_WIDTH_S = 1e-6
FINE_LIMIT_S = 0.01
COARSE_RATIO = 1.001
#: the last bin holds everything from about 1000 s up
COARSE_BINS = int(math.ceil(math.log(1e3 / FINE_LIMIT_S) / math.log(COARSE_RATIO))) + 1
_N_FINE = int(round(FINE_LIMIT_S / FINE_WIDTH_S))
_LOG_RATIO = math.log(COARSE_RATIO)


class DurationHistogram:
    """Durations (s, >= 0; a negative one counts as 0) in a fixed set of bins, for percentiles
    in O(1) memory: 10,000 bins of 1 us below 10 ms, then bins 0.1 % wider each up to 1000 s
    (11,520 more; the last also holds anything longer). :meth:`percentile` is the one of
    ``numpy.percentile`` (linear between the two nearest ranks) computed on bin centres: it is
    within half a bin of the exact one (0.5 us below 10 ms, 0.05 % above), for any count."""

    def __init__(self) -> None:
        self.counts = np.zeros(_N_FINE + COARSE_BINS, dtype=np.int64)
        self.n = 0

    @staticmethod
    def bin_of(x: float) -> int:
        if not x > 0.0:      # also NaN
            return 0
        if x < FINE_LIMIT_S:
            return int(x / FINE_WIDTH_S)
        return _N_FINE + min(int(math.log(x / FINE_LIMIT_S) / _LOG_RATIO), COARSE_BINS - 1)

    @staticmethod
    def centre(b: np.ndarray) -> np.ndarray:
        """The centre of bins ``b`` (s)."""
        b = np.asarray(b)
        fine = (b + 0.5) * FINE_WIDTH_S
        coarse = FINE_LIMIT_S * COARSE_RATIO ** (np.maximum(b - _N_FINE, 0) + 0.5)
        return np.where(b < _N_FINE, fine, coarse)

    def add(self, x: float) -> None:
        self.counts[self.bin_of(x)] += 1
        self.n += 1

    def percentile(self, q: float) -> float | None:
        """The ``q``-th percentile (0..100) of the durations added (s); None if none were."""
        if self.n == 0:
            return None
        h = (self.n - 1) * q / 100.0
        lo, hi = math.floor(h), math.ceil(h)
        cum = np.cumsum(self.counts)
        b_lo, b_hi = np.searchsorted(cum, [lo + 1, hi + 1])   # bins of ranks lo and hi
        c_lo, c_hi = self.centre(np.array([b_lo, b_hi]))
        return float(c_lo + (h - lo) * (c_hi - c_lo))


class LoopTiming:
    """A control loop's timing from each step's wall times (s) of sensor arrival and answer, in
    O(1) memory: the overrun count exactly, jitter and compute time as
    :class:`DurationHistogram` s.

    overrun: the answer left more than one period after its sensor sample arrived;
    jitter: |interval between sensor arrivals - period|; compute: answer - arrival.
    """

    def __init__(self, period_s: float) -> None:
        self.period_s = period_s
        self.steps = 0
        self.overruns = 0
        self.jitter = DurationHistogram()
        self.compute = DurationHistogram()
        self._last_arrive: float | None = None

    def add(self, arrive: float, done: float) -> None:
        """One step: its sensor sample arrived at ``arrive``, its answer left at ``done``."""
        busy = done - arrive
        self.steps += 1
        if busy > self.period_s:
            self.overruns += 1
        self.compute.add(busy)
        if self._last_arrive is not None:
            self.jitter.add(abs(arrive - self._last_arrive - self.period_s))
        self._last_arrive = arrive

    def stats(self) -> dict:
        """``rate_hz``, ``steps``, ``overrun_ratio``, ``jitter_p50_us`` / ``_p99_us``,
        ``compute_p50_us`` / ``_p99_us`` (us, to the histogram's resolution); with fewer than
        two steps only the first three (``overrun_ratio`` and ``jitter_p99_us`` None)."""
        if self.steps < 2:
            return {"rate_hz": 1.0 / self.period_s, "steps": self.steps, "overrun_ratio": None,
                    "jitter_p99_us": None}

        def us(h: DurationHistogram, q: float) -> float:
            return h.percentile(q) * 1e6

        return {
            "rate_hz": round(1.0 / self.period_s, 6), "steps": self.steps,
            "overrun_ratio": self.overruns / self.steps,
            "jitter_p99_us": us(self.jitter, 99), "jitter_p50_us": us(self.jitter, 50),
            "compute_p50_us": us(self.compute, 50), "compute_p99_us": us(self.compute, 99),
        }

"""Telemetry held in memory one chunk at a time (no I/O here: the sink does it).

A process core (the firmware's, the SITL world's) fills a dict of preallocated arrays, one row
per logged sample. With a sink attached (a :class:`flightstack.record.RecordWriter` or anything
with ``append(log, n)``), only ``chunk`` rows are kept: each full chunk, and the rest on
:meth:`ChunkedLog.flush_log`, is handed to the sink, so memory stays O(1) in the flight's length.
"""

from __future__ import annotations

import numpy as np


class ChunkedLog:
    """Mixin: ``self.log`` (dict of arrays, rows = samples), ``self.n_logged``, ``self.sink``."""

    sink = None

    def attach_sink(self, sink, chunk: int) -> None:
        """Keep only ``chunk`` samples in memory and hand every full chunk to ``sink.append(log,
        n)`` (a :class:`flightstack.record.RecordWriter`); :meth:`flush_log` hands the rest."""
        self.log = {k: np.zeros((chunk, *v.shape[1:])) for k, v in self.log.items()}
        self.n_logged = 0
        self.sink = sink

    def flush_log(self) -> None:
        """Hand the samples held in memory to the sink (no-op without one)."""
        if self.sink is not None and self.n_logged:
            n, self.n_logged = self.n_logged, 0
            self.sink.append(self.log, n)

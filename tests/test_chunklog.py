"""The record's chunks (flightstack/chunklog.py `ChunkedLog`, flightstack/record.py
`first_chunk`): every row reaches the sink once and in order whatever the first chunk's size
and whether the write is deferred; a deferred chunk is written when its owner asks, at the
latest by the next row; the processes of one `run` write at different phases."""

from __future__ import annotations

import numpy as np
import pytest

from flightstack.chunklog import ChunkedLog
from flightstack.record import first_chunk


class _Sink:
    def __init__(self) -> None:
        self.rows: list[np.ndarray] = []
        self.sizes: list[int] = []

    def append(self, log, n: int) -> None:
        self.sizes.append(n)
        self.rows.extend(log["x"][:n].copy())


class _Owner(ChunkedLog):
    """Logs one row per step the way the firmware and the SITL world do."""

    def __init__(self, width: int = 3) -> None:
        self.log = {"x": np.zeros((1, width))}
        self.n_logged = 0

    def row(self, value: np.ndarray) -> None:
        self.make_room()
        self.log["x"][self.n_logged] = value
        self.row_logged()


@pytest.mark.parametrize("deferred", [False, True])
@pytest.mark.parametrize("first", [None, 1, 7, 10])
def test_every_row_reaches_the_sink_once_in_order(first, deferred):
    rng = np.random.default_rng(3)
    rows = rng.normal(size=(97, 3))
    owner, sink = _Owner(), _Sink()
    owner.attach_sink(sink, 10, first=first, deferred=deferred)
    for k, r in enumerate(rows):
        owner.row(r)
        if deferred and k % 3 == 0:    # the owner finds time only at some steps
            owner.flush_if_due()
        assert owner.n_logged <= 10    # memory: never more than one chunk
    owner.flush_log()
    assert np.array_equal(np.array(sink.rows), rows)
    assert sum(sink.sizes) == len(rows)
    assert all(s <= 10 for s in sink.sizes)
    if not deferred:   # written by the row that fills a chunk: first chunk, then full ones
        f = 10 if first is None else first
        assert sink.sizes[0] == f and set(sink.sizes[1:-1]) <= {10}


def test_a_deferred_chunk_waits_for_its_owner_then_for_the_next_row():
    owner, sink = _Owner(), _Sink()
    owner.attach_sink(sink, 4, first=2, deferred=True)
    owner.row(np.ones(3))
    owner.row(2 * np.ones(3))
    assert owner.flush_due and sink.sizes == []      # full, not written by the row
    owner.flush_if_due()
    assert sink.sizes == [2] and not owner.flush_due
    for v in range(4):
        owner.row(np.full(3, v))
    assert owner.flush_due and sink.sizes == [2]
    owner.row(np.full(3, 9.0))                         # no flush_if_due: the next row writes
    assert sink.sizes == [2, 4] and owner.n_logged == 1


def test_without_a_sink_nothing_is_due():
    owner = _Owner()
    owner.log = {"x": np.zeros((5, 3))}
    for v in range(5):
        owner.row(np.full(3, v))
    assert not owner.flush_due
    owner.flush_if_due()
    assert owner.n_logged == 5


def test_first_chunk_must_fit():
    with pytest.raises(ValueError, match="1..10"):
        _Owner().attach_sink(_Sink(), 10, first=11)
    with pytest.raises(ValueError, match="1..10"):
        _Owner().attach_sink(_Sink(), 10, first=0)


@pytest.mark.parametrize("n", [1, 4, 16, 64])
@pytest.mark.parametrize("chunk", [1, 10, 50])
def test_first_chunks_spread_the_writes_of_one_run(n, chunk):
    """SITL slot 0, vehicle i slot i + 1: as many distinct phases as the chunk allows."""
    sizes = [first_chunk(chunk, s, n + 1) for s in range(n + 1)]
    assert all(1 <= f <= chunk for f in sizes)
    assert sizes[0] == chunk
    assert len(set(sizes)) == min(n + 1, chunk)
    with pytest.raises(ValueError):
        first_chunk(chunk, n + 1, n + 1)

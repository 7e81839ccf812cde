"""The flight recorder's memory stays flat however long the flight (issue 21: the station grew
0.16 MB a minute with two drones in the bench soak; a census of its live objects found one growing
type, mcap's ChunkIndex, one per 64 KB chunk kept by the writer until the file is closed)."""

from __future__ import annotations

import gc
import tracemalloc

from mcap.reader import make_reader
from mcap.records import ChunkIndex

from groundstation.replay import recorder as rec_mod
from groundstation.replay.recorder import FlightRecorder

CHUNKS = 1500


def _live_chunk_indexes() -> int:
    return sum(isinstance(o, ChunkIndex) for o in gc.get_objects())


def _wait_written(recorder: FlightRecorder, n: int) -> None:
    import time

    end = time.monotonic() + 60.0      # a bound, not a timing: the writer thread catches up
    while recorder.written < n and time.monotonic() < end:
        time.sleep(0.005)
    assert recorder.written >= n


def test_chunk_indexes_do_not_accumulate_in_memory_and_the_file_keeps_them(tmp_path, monkeypatch):
    # tiny chunks, so that each loop-timing message cuts one: CHUNKS chunks in a fraction of a second
    monkeypatch.setattr(rec_mod, "CHUNK_BYTES", 64)
    path = tmp_path / "long.mcap"
    recorder = FlightRecorder(path, {"package_version": "test"}, flush_period_s=3600.0)
    base = _live_chunk_indexes()
    tracemalloc.start()
    try:
        for k in range(CHUNKS // 3):
            recorder.loop_timing(k * 0.01, {"cf1": 0.5, "cf2": 0.6}, 0.1)
        _wait_written(recorder, 1 + CHUNKS // 3)
        warm = tracemalloc.take_snapshot()
        for k in range(CHUNKS // 3, CHUNKS):
            recorder.loop_timing(k * 0.01, {"cf1": 0.5, "cf2": 0.6}, 0.1)
        _wait_written(recorder, 1 + CHUNKS)
        grown = sum(s.size_diff for s in tracemalloc.take_snapshot().compare_to(warm, "filename")
                    if "mcap" in s.traceback[0].filename or "recorder" in s.traceback[0].filename)
        live = _live_chunk_indexes() - base
    finally:
        tracemalloc.stop()
        recorder.close()
    # before: one ChunkIndex object (432 bytes) per chunk, 430 KB over these 1000 chunks
    assert live < 10, live
    assert grown < 100_000, grown
    # the file is whole: every chunk indexed in its summary, in order, every message there
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    offsets = [c.chunk_start_offset for c in summary.chunk_indexes]
    assert len(offsets) == summary.statistics.chunk_count >= CHUNKS
    assert offsets == sorted(offsets)
    with open(path, "rb") as f:
        topics = [channel.topic for _, channel, _ in make_reader(f).iter_messages()]
    assert topics.count("/loop") == CHUNKS and topics[0] == "/run_info"

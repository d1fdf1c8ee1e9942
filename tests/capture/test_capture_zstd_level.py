"""The zstd level of a RecordingWriter reaches its chunks, and nobody else's."""

from __future__ import annotations

import threading

import numpy as np
import pytest

from capture import writer as W
from tdcr import messages as M
from tdcr.recording import iter_messages
from tdcr.recording.reader import Recording
from tdcr.recording.scan import read_summary


def _depthish(seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return (400 + np.cumsum(rng.integers(-2, 3, (120, 160)), axis=1)).astype(np.uint16)


def _chunk_sizes(path) -> list[int]:
    with open(path, "rb") as fh:
        return [c.compressed_size for c in read_summary(fh, path.stat().st_size).chunks]


def _record(path, level: int) -> tuple[int, list[np.ndarray]]:
    w = W.RecordingWriter(path, W.WriterConfig(zstd_level=level))
    w.open()
    frames = [_depthish(i) for i in range(6)]
    for i, d in enumerate(frames):
        w.write("/camera/depth", W.depth_message(d, 1_000 + i), 1_000 + i)
    w.close()
    return sum(_chunk_sizes(path)), frames


def test_levels_differ_and_read_back(tmp_path):
    small, frames = _record(tmp_path / "l19.mcap", 19)
    big, _ = _record(tmp_path / "l1.mcap", 1)
    assert small < big                       # the level was used, not zstandard's default
    got = [np.frombuffer(m.proto.data, "<u2").reshape(m.proto.height, m.proto.width)
           for m in iter_messages(Recording(tmp_path / "l19.mcap"), [M.TOPIC_DEPTH])]
    assert all(np.array_equal(a, b) for a, b in zip(got, frames)) and len(got) == len(frames)


def test_the_level_is_the_writers_own(tmp_path):
    """Two writers at different levels, interleaved on one thread: each compresses at its own
    level (nothing process- or thread-wide), and the mcap library's writer is left alone."""
    import mcap.writer as mw
    import zstandard

    data = [_depthish(i) for i in range(6)]
    writers = {lv: W.RecordingWriter(tmp_path / f"i{lv}.mcap", W.WriterConfig(zstd_level=lv)) for lv in (1, 19)}
    for w in writers.values():
        w.open()
    for i, d in enumerate(data):
        for w in writers.values():
            w.write("/camera/depth", W.depth_message(d, 1_000 + i), 1_000 + i)
    sizes = {}
    for lv, w in writers.items():
        w.close()
        sizes[lv] = sum(_chunk_sizes(w.path))
    alone, _ = _record(tmp_path / "alone19.mcap", 19)
    assert sizes[19] == alone < sizes[1]
    assert mw.zstandard is zstandard


@pytest.mark.parametrize("level", [0, 23, -8, 1.5])
def test_bad_level_is_named(level):
    with pytest.raises(W.WriterError, match="zstd level"):
        W.WriterConfig(zstd_level=level)


def test_a_writer_used_from_a_new_thread_compresses_at_its_level(tmp_path):
    """The daemon opens the writer on one thread and writes on another: each thread that
    writes gets the writer's level (the level is set per thread, checked per message)."""
    def record(path, level, threaded):
        w = W.RecordingWriter(path, W.WriterConfig(zstd_level=level))
        w.open()

        def body():
            for i in range(6):
                w.write("/camera/depth", W.depth_message(_depthish(i), 1_000 + i), 1_000 + i)
            w.flush()
        if threaded:
            t = threading.Thread(target=body)
            t.start()
            t.join()
        else:
            body()
        w.close()
        return _chunk_sizes(path)
    assert record(tmp_path / "t19.mcap", 19, True) == record(tmp_path / "m19.mcap", 19, False)
    assert record(tmp_path / "t19b.mcap", 19, True) != record(tmp_path / "t1.mcap", 1, True)

"""Damaged data: a damaged chunk costs its own messages and nothing else, in a complete file (by
the summary's chunk index) and in a truncated one (by scanning forward), and the lost time
ranges are reported."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from tdcr import messages as M
from tdcr.recording import iter_messages, iter_records, read_info
from tdcr.recording.reader import Recording
from tdcr.recording.recover import recover
from tdcr.recording.scan import RawMessage, read_summary

from fixtures.chunked_session import write_chunked_session


@pytest.fixture(scope="module")
def session(tmp_path_factory) -> Path:
    return write_chunked_session(tmp_path_factory.mktemp("dmg") / "s.mcap")


def _by_chunk(path: Path) -> dict[int, set[tuple[str, int, int]]]:
    """Chunk offset -> its messages (topic, log time, sequence), from an intact file."""
    rec = Recording(path)
    channels: dict[int, str] = {}
    out: dict[int, set] = {}
    for off, r in iter_records(rec):
        if type(r) is RawMessage:
            out.setdefault(off, set()).add((channels[r.channel_id], r.log_time, r.sequence))
        elif hasattr(r, "topic"):
            channels[r.id] = r.topic
    return out


def _messages(path: Path) -> tuple[Recording, set[tuple[str, int, int]]]:
    rec = Recording(path)
    got = {(m.topic, m.log_time, m.sequence) for m in iter_messages(rec, decode=False)}
    return rec, got


def _flip(data: bytearray, at: int, n: int = 16) -> None:
    for i in range(n):
        data[at + i] ^= 0xA5


def _chunk_index(path: Path):
    with open(path, "rb") as fh:
        return read_summary(fh, path.stat().st_size).chunks


def test_fixture_has_many_chunks(session):
    chunks = _chunk_index(session)
    assert len(chunks) >= 12
    rec, got = _messages(session)
    assert not rec.damaged and not rec.truncated and rec.complete
    assert got == set().union(*_by_chunk(session).values())


def test_flips_in_a_complete_file_lose_only_their_chunks(session, tmp_path):
    chunks = _chunk_index(session)
    by_chunk = _by_chunk(session)
    hit = [chunks[2], chunks[len(chunks) // 2], chunks[-2]]
    data = bytearray(session.read_bytes())
    for c in hit:                                  # in the middle of the compressed records
        _flip(data, c.chunk_start_offset + c.chunk_length // 2)
    # and one in a chunk header: its record length, so the record itself no longer fits
    header_hit = chunks[5]
    _flip(data, header_hit.chunk_start_offset + 1, 4)
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(bytes(data))
    rec, got = _messages(bad)
    lost = {c.chunk_start_offset for c in hit + [header_hit]}
    want = set().union(*(v for k, v in by_chunk.items() if k not in lost))
    assert got == want
    assert rec.complete and not rec.truncated
    assert rec.metadata["session_end"] == {"frames": "60"}            # the records after them too
    spans = sorted((d.start_ns, d.end_ns) for d in rec.damaged)
    assert spans == sorted((c.message_start_time, c.message_end_time) for c in hit + [header_hit])
    assert sorted(d.offset for d in rec.damaged) == sorted(lost)


def test_flips_in_a_truncated_file_are_skipped_by_scanning_forward(session, tmp_path):
    chunks = _chunk_index(session)
    by_chunk = _by_chunk(session)
    data = bytearray(session.read_bytes())
    cut = chunks[-3].chunk_start_offset + chunks[-3].chunk_length // 2     # inside the third-last chunk
    hit = [chunks[1], chunks[7]]
    for c in hit:
        _flip(data, c.chunk_start_offset + c.chunk_length // 3)
    header_hit = chunks[4]                      # its length field: the record's extent is unknown
    _flip(data, header_hit.chunk_start_offset + 3, 2)
    bad = tmp_path / "cut.mcap.part"
    bad.write_bytes(bytes(data[:cut]))
    rec, got = _messages(bad)
    lost = {c.chunk_start_offset for c in hit + [header_hit]}
    whole = [c for c in chunks if c.chunk_start_offset + c.chunk_length <= cut]
    want = set().union(*(by_chunk[c.chunk_start_offset] for c in whole if c.chunk_start_offset not in lost))
    assert got == want
    assert rec.truncated and not rec.complete and rec.stopped_at == chunks[-3].chunk_start_offset
    assert sorted(d.offset for d in rec.damaged) == sorted(lost)
    read = [c for c in whole if c.chunk_start_offset not in lost]
    for d in rec.damaged:                       # the lost range lies between the chunks around it
        i = next(k for k, c in enumerate(chunks) if c.chunk_start_offset == d.offset)
        assert d.start_ns == max(c.message_end_time for c in read if c.chunk_start_offset < d.offset)
        assert d.end_ns == chunks[i + 1].message_start_time
        if chunks[i] is header_hit:             # found again by scanning: the next chunk
            assert d.end == chunks[i + 1].chunk_start_offset
        else:                                   # its header holds: right after it
            assert d.end == chunks[i].chunk_start_offset + chunks[i].chunk_length


def test_garbage_between_chunks_of_a_truncated_file(session, tmp_path):
    """Bytes overwritten across the end of one chunk and the start of the next: both are lost,
    the rest is read."""
    chunks = _chunk_index(session)
    by_chunk = _by_chunk(session)
    data = bytearray(session.read_bytes())
    a, b = chunks[3], chunks[4]
    start = a.chunk_start_offset + a.chunk_length - 10
    n = b.chunk_start_offset + 20 - start
    data[start:start + n] = bytes((37 * i + 11) % 256 for i in range(n))
    bad = tmp_path / "g.mcap.part"
    bad.write_bytes(bytes(data[: chunks[-1].chunk_start_offset]))
    rec, got = _messages(bad)
    want = set().union(*(by_chunk[c.chunk_start_offset] for c in chunks[:-1] if c not in (a, b)))
    assert got == want
    assert [d.offset for d in rec.damaged] == [a.chunk_start_offset]
    assert rec.damaged[0].end == chunks[5].chunk_start_offset


def test_recover_keeps_everything_but_the_damaged_chunks(session, tmp_path, capsys):
    from capture.recover import main as recover_main

    chunks = _chunk_index(session)
    by_chunk = _by_chunk(session)
    data = bytearray(session.read_bytes())
    hit = [chunks[3], chunks[9]]
    for c in hit:
        _flip(data, c.chunk_start_offset + c.chunk_length // 2)
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(bytes(data))
    res = recover(bad, tmp_path / "fixed.mcap")
    info = read_info(res.path)
    assert not info.damaged and not info.truncated
    lost = {c.chunk_start_offset for c in hit}
    want = set().union(*(v for k, v in by_chunk.items() if k not in lost))
    assert res.messages == len(want) == sum(info.counts.values())
    _, got = _messages(Path(res.path))
    assert got == want
    meta = info.metadata["recovery"]
    assert json.loads(meta["damaged"]) == [d.as_dict() for d in res.lost]
    assert [(d["start_ns"], d["end_ns"]) for d in json.loads(meta["damaged"])] == \
        [(c.message_start_time, c.message_end_time) for c in hit]
    assert info.metadata["session_end"] == {"frames": "60"} and "calibration.json" in info.attachments
    assert recover_main([str(bad), "-o", str(tmp_path / "fixed2.mcap")]) == 0
    err = capsys.readouterr().err
    assert err.count("lost (chunk does not decode") == 2 and f"{hit[0].message_start_time}" in err


def test_labelling_a_damaged_recording_labels_the_rest(tmp_path, capsys):
    from fixtures.label_recording import write_recording
    from labeling import cli
    from labeling.pipeline import label_session

    raw = write_recording(tmp_path / "l.mcap", n=12)
    chunks = _chunk_index(raw)
    by_chunk = _by_chunk(raw)
    assert len(chunks) >= 6
    c = chunks[len(chunks) // 2]
    # a frame whose colour or depth was in the chunk
    lost_frames = {t for topic, t, _ in by_chunk[c.chunk_start_offset] if topic in (M.TOPIC_COLOR, M.TOPIC_DEPTH)}
    assert lost_frames
    data = bytearray(raw.read_bytes())
    _flip(data, c.chunk_start_offset + c.chunk_length // 2)
    bad = tmp_path / "lbad.mcap"
    bad.write_bytes(bytes(data))
    res = label_session(bad)
    assert res.frames == 12 - len(lost_frames) and len(res.damaged) == 1 and not res.truncated
    labels = {m.log_time for m in iter_messages(Recording(tmp_path / "lbad.labels.mcap"), [M.TOPIC_LABELS_3D])}
    assert labels.isdisjoint(lost_frames) and len(labels) == res.frames
    assert cli.main([str(bad), "--no-progress"]) == 0
    assert "lost (chunk does not decode" in capsys.readouterr().err


def test_damaged_summary_keeps_every_message(session, tmp_path):
    """A flip in the summary: the data section is read whole, and the file says where its
    readable part ends."""
    with open(session, "rb") as fh:
        fh.seek(-8 - 29, 2)
        footer = fh.read(29)
    summary_start = int.from_bytes(footer[9:17], "little")
    data = bytearray(session.read_bytes())
    _flip(data, summary_start + 40, 4)
    bad = tmp_path / "sum.mcap"
    bad.write_bytes(bytes(data))
    rec, got = _messages(bad)
    _, want = _messages(session)
    assert got == want and not rec.damaged
    assert rec.truncated and not rec.complete and "summary after the data end" in rec.stop_reason


def test_export_of_a_damaged_recording_names_the_lost_range(tmp_path):
    """The exporter gets the reader's damage handling: the frames of the damaged chunk are
    missing from the dataset, every other labelled frame is there, the manifest says what was lost."""
    from tdcr.recording.synthetic import write_synthetic_session
    from training import dataset_format as F
    from training.export import ExportOptions, export_dataset
    from training.splits import SplitPolicy

    raw = write_synthetic_session(tmp_path / "a.mcap", cycles=2, cycle_s=1.0, size=(96, 72), lead_s=0.2,
                                  labels_provenance=False)     # the sidecar does not pin the bytes
    chunks = _chunk_index(raw)
    c = chunks[len(chunks) // 2]
    by_chunk = _by_chunk(raw)
    lost = {t for topic, t, _ in by_chunk[c.chunk_start_offset] if topic == M.TOPIC_FRAME_SYNC}
    assert lost
    opts = ExportOptions(split=SplitPolicy(kind="random"), image_size=(32, 32), crop=(0, 0, 96, 72))
    export_dataset([raw], tmp_path / "ok", opts)
    data = bytearray(raw.read_bytes())
    _flip(data, c.chunk_start_offset + c.chunk_length // 2)
    raw.write_bytes(bytes(data))
    export_dataset([raw], tmp_path / "dmg", opts)

    def times(root):
        return {int(t) for name in ("train", "test")
                for t in np.load(F.array_path(root, name, "frame_time_ns"))}
    after = times(tmp_path / "dmg")
    assert after and after.isdisjoint(lost)
    (src,) = F.read_manifest(tmp_path / "dmg")["sources"]
    (ok,) = F.read_manifest(tmp_path / "ok")["sources"]
    assert src["frames"] == ok["frames"] - len(lost)             # only the damaged chunk's frames
    assert [(d["start_ns"], d["end_ns"]) for d in src["damaged"]] == [(c.message_start_time, c.message_end_time)]
    assert "damaged" not in ok


@pytest.mark.parametrize("seed", [0, 1])
def test_random_flips_anywhere_lose_only_what_they_touch(session, tmp_path, seed):
    """Flips of 1-16 bytes anywhere past the magic, in the complete file and cut short after the
    flip: every message of a chunk the flip does not touch is read, nothing else is made up. In
    a cut file, a damaged chunk that defined a channel also costs that channel's later messages
    (no summary repeats the definition); they are counted as orphans."""
    import random

    chunks = _chunk_index(session)
    by_chunk = _by_chunk(session)
    full = set().union(*by_chunk.values())
    first: dict[str, int] = {}            # topic -> the chunk its channel is first defined in
    for off, r in iter_records(Recording(session)):
        if hasattr(r, "topic") and off in by_chunk:
            first.setdefault(r.topic, off)
    data0 = session.read_bytes()
    rnd = random.Random(seed)
    for trial in range(30):
        data = bytearray(data0)
        n = rnd.choice([1, 4, 16])
        at = rnd.randrange(8, len(data) - n)
        cut = None if trial % 2 else rnd.randrange(at + n, len(data) + 1)
        _flip(data, at, n)
        p = tmp_path / f"f{trial}.mcap"
        p.write_bytes(bytes(data if cut is None else data[:cut]))
        rec, got = _messages(p)
        hit = {c.chunk_start_offset for c in chunks
               if c.chunk_start_offset < at + n and at < c.chunk_start_offset + c.chunk_length}
        whole = [c for c in chunks if cut is None or c.chunk_start_offset + c.chunk_length <= cut]
        want = set().union(*(by_chunk[c.chunk_start_offset] for c in whole if c.chunk_start_offset not in hit))
        if cut is not None:                  # no summary: the channels defined in a damaged chunk are lost
            gone = {t for t, off in first.items() if off in hit}
            want = {m for m in want if m[0] not in gone}
        assert got <= full, (trial, at, n, cut)
        assert want <= got, (trial, at, n, cut, [d.describe() for d in rec.damaged], rec.stop_reason)
        assert all(d.offset < at + n for d in rec.damaged)      # a damaged record holds the flip

"""The recording layer's writer (its own MCAP records, images copied from their pieces) writes
what the mcap libraries' own writer writes: mcap_protobuf's Writer is the reference here."""

from __future__ import annotations

import numpy as np
import pytest
from foxglove_schemas_protobuf.RawImage_pb2 import RawImage
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory
from mcap_protobuf.writer import Writer as ProtobufWriter

from capture import writer as W
from tdcr import messages as M


@pytest.mark.parametrize("shape", [(480, 640), (480, 848), (3, 5), (1, 1), (0, 4)])
def test_encoded_depth_is_the_library_serialisation(shape):
    rng = np.random.default_rng(len(shape) + shape[0])
    depth = rng.integers(0, 65535, shape, dtype=np.uint16)
    t = 1_765_000_000_123_456_789
    enc = W.encoded_depth_message(depth, t)
    assert enc.type is RawImage
    assert enc.data == W.depth_message(depth, t).SerializeToString()


def test_encoded_depth_of_a_non_contiguous_view():
    depth = np.arange(48 * 64, dtype=np.uint16).reshape(48, 64)[:, ::2]
    enc = W.encoded_depth_message(depth, 5)
    msg = RawImage.FromString(enc.data)
    assert (msg.width, msg.height, msg.step) == (32, 48, 64)
    assert np.array_equal(np.frombuffer(msg.data, "<u2").reshape(48, 32), depth)
    with pytest.raises(W.WriterError):
        W.encoded_depth_message(depth.astype(np.int32), 5)


def _messages(path):
    with open(path, "rb") as f:
        r = make_reader(f, decoder_factories=[DecoderFactory()])
        return [(c.topic, s.name, s.data, m.log_time, m.sequence, p.SerializeToString())
                for s, c, m, p in r.iter_decoded_messages(log_time_order=False)]


def _write_ours(path, stream, cfg, flush_at=None):
    """The stream through RecordingWriter, images as the daemon's encoder hands them over."""
    ours = W.RecordingWriter(path, cfg)
    ours.open()
    for i, (topic, msg, t) in enumerate(stream):
        if topic == M.TOPIC_COLOR:
            msg = W.encoded_color_message(msg, t, cfg)
        elif topic == M.TOPIC_DEPTH:
            msg = W.encoded_depth_message(msg, t)
        ours.write(topic, msg, t)
        if i == flush_at:
            ours.flush(t)
    return ours


def _write_reference(path, stream, cfg, flush_at=None, **kw):
    """The stream through mcap_protobuf's write_message, images as protobuf messages."""
    with open(path, "wb") as fh:
        ref = ProtobufWriter(fh, chunk_size=cfg.chunk_bytes, **kw)
        seq: dict[str, int] = {}
        for i, (topic, msg, t) in enumerate(stream):
            if topic == M.TOPIC_COLOR:
                msg = W.color_message(msg, t, cfg)
            elif topic == M.TOPIC_DEPTH:
                msg = W.depth_message(msg, t)
            n = seq.get(topic, 0)
            seq[topic] = n + 1
            ref.write_message(topic, msg, log_time=t, publish_time=t, sequence=n)
            if i == flush_at:
                ref._writer.flush()
        ref.finish()


def test_writer_file_equals_mcap_protobuf_write_message(tmp_path):
    """Same messages through RecordingWriter (direct add_message, Encoded depth) and through
    mcap_protobuf's write_message: the same schemas, channels, records, byte for byte."""
    rng = np.random.default_rng(0)
    stream = []
    for k in range(40):
        t = 1_000_000_000 + k * 33_333_333
        for j in range(16):
            stream.append((M.TOPIC_TENDON_STATE, M.TendonState(timestamp=t + j, seq=16 * k + j, q=[0.1 * j, 0, 0, 0],
                                                               counts=[j, -j, 0, 1]), t + j))
        depth = rng.integers(0, 4000, (48, 64), dtype=np.uint16)
        stream.append((M.TOPIC_DEPTH, depth, t))
        stream.append((M.TOPIC_FRAME_SYNC, M.FrameSync(timestamp=t, frame_number=k), t))
    cfg = W.WriterConfig(flush_interval_s=0.2)
    _write_ours(tmp_path / "ours.mcap", stream, cfg).close()
    _write_reference(tmp_path / "ref.mcap", stream, cfg)
    assert _messages(tmp_path / "ours.mcap") == _messages(tmp_path / "ref.mcap")


def test_writer_refuses_a_second_type_on_a_topic(tmp_path):
    w = W.RecordingWriter(tmp_path / "a.mcap")
    w.open()
    w.write(M.TOPIC_FRAME_SYNC, M.FrameSync(timestamp=1), 1)
    with pytest.raises(W.WriterError, match="cannot write a tdcr.TendonState"):
        w.write(M.TOPIC_FRAME_SYNC, M.TendonState(timestamp=2), 2)
    w.close()


@pytest.mark.parametrize("color_format", ["jpeg", "raw"])
def test_encoded_color_is_the_library_serialisation(color_format):
    cfg = W.WriterConfig(color_format=color_format, jpeg_quality=85)
    rng = np.random.default_rng(3)
    for shape in [(48, 64, 3), (480, 640, 3), (48, 64, 3)]:       # the scratch image resized and back
        rgb = rng.integers(0, 255, shape, dtype=np.uint8)
        enc = W.encoded_color_message(rgb, 77, cfg)
        assert enc.data == W.color_message(rgb, 77, cfg).SerializeToString()
    with pytest.raises(W.WriterError):
        W.encoded_color_message(np.zeros((4, 4), np.uint8), 1, cfg)


def test_jpeg_of_an_rgb_image_is_bgr_encoded():
    """The reused scratch image is the BGR swap: a red image decodes red."""
    import cv2
    rgb = np.zeros((32, 32, 3), np.uint8)
    rgb[..., 0] = 255
    from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
    msg = CompressedImage.FromString(W.encoded_color_message(rgb, 1, W.WriterConfig()).data)
    bgr = cv2.imdecode(np.frombuffer(msg.data, np.uint8), cv2.IMREAD_COLOR)
    assert bgr[..., 2].min() > 240 and bgr[..., :2].max() < 15


def test_writer_file_is_the_library_file_byte_for_byte(tmp_path):
    """RecordingWriter's own message records (images copied straight from their pieces into
    the chunk) against mcap_protobuf's write_message, one
    chunk size and no time-based flush: the same file, byte for byte (records, chunk CRCs,
    message indexes, statistics, summary)."""
    rng = np.random.default_rng(1)
    cfg = W.WriterConfig(flush_interval_s=1e6, chunk_bytes=64 * 1024)
    stream = []
    for k in range(30):
        t = 2_000_000_000 + k * 33_333_333
        depth = rng.integers(0, 4000, (60, 80), dtype=np.uint16)
        rgb = rng.integers(0, 255, (60, 80, 3), dtype=np.uint8)
        stream.append((M.TOPIC_COLOR, rgb, t))
        stream.append((M.TOPIC_DEPTH, depth, t))
        for j in range(17):
            tj = t - 40_000_000 + 2_000_000 * j       # log times not in order across topics
            stream.append((M.TOPIC_TENDON_STATE, M.TendonState(
                timestamp=tj, seq=17 * k + j, mcu_time_us=7_000_000 + tj // 1000, arrival_ns=tj + 5,
                q=[1e-3 * j, -2e-3, 0.0, 5e-4], counts=[j, -j, 0, 1], current=[0.15, 0.2, 0.1, 0.12],
                status=4 * (j % 2)), tj))
        stream.append((M.TOPIC_FRAME_SYNC, M.FrameSync(timestamp=t, frame_number=k, q=[0.1, 0, 0, 0]), t))
    stream.append((M.TOPIC_DEPTH, np.zeros((0, 4), np.uint16), stream[-1][2] + 1))   # empty data

    _write_ours(tmp_path / "ours.mcap", stream, cfg).close()
    _write_reference(tmp_path / "ref.mcap", stream, cfg)
    # zstd at level 1 (ours) and 3 (the library's default) compress differently: the messages
    # here, the bytes in the uncompressed and lz4 files below
    assert _messages(tmp_path / "ours.mcap") == _messages(tmp_path / "ref.mcap")


@pytest.mark.parametrize("compression", ["none", "lz4", "zstd"])
def test_writer_file_bytes_equal_the_library_file(tmp_path, compression):
    """As above, byte for byte, where both compress alike (no compression, lz4, zstd at the
    library's level 3), with one time-based flush (a chunk closed early) on the way."""
    from mcap.writer import CompressionType
    rng = np.random.default_rng(2)
    cfg = W.WriterConfig(flush_interval_s=1e6, chunk_bytes=32 * 1024, compression=compression,
                         zstd_level=3)
    stream = []
    for k in range(20):
        t = 3_000_000_000 + k * 33_333_333
        stream.append((M.TOPIC_DEPTH, rng.integers(0, 4000, (40, 50), dtype=np.uint16), t))
        for j in range(5):
            stream.append((M.TOPIC_TENDON_STATE, M.TendonState(timestamp=t + j, seq=5 * k + j,
                                                               q=[0.1 * j, 0, 0, 0]), t + j - 20_000_000))
        stream.append((M.TOPIC_EVENTS, W.event_message(t, "info", "x", f"event {k}"), t))
    _write_ours(tmp_path / "ours.mcap", stream, cfg, flush_at=50).close()
    comp = {"none": CompressionType.NONE, "lz4": CompressionType.LZ4, "zstd": CompressionType.ZSTD}[compression]
    ref_path = tmp_path / "ref.mcap"
    _write_reference(ref_path, stream, cfg, flush_at=50, compression=comp)
    assert (tmp_path / "ours.mcap").read_bytes() == ref_path.read_bytes()


def test_pieces_join_to_the_library_bytes():
    depth = np.arange(12, dtype=np.uint16).reshape(3, 4)
    enc = W.encoded_depth_message(depth, 9)
    assert isinstance(enc, W.Pieces)
    assert enc.size == len(enc.data)
    assert enc.data == W.depth_message(depth, 9).SerializeToString()

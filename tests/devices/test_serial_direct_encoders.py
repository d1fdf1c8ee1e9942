"""The direct frame encoders (no message built) write what encoding the message writes."""

from __future__ import annotations

import numpy as np
import pytest

from capture.motors import protocol as P


def test_encode_move_is_encode_of_the_message():
    rng = np.random.default_rng(0)
    for _ in range(2000):
        seq = int(rng.integers(0, 0x10000))
        target = tuple(int(v) for v in rng.integers(-2**31, 2**31, 4))
        if rng.random() < 0.3:
            target = tuple(int(v) for v in rng.integers(-300, 300, 4))   # zero bytes: COBS codes
        speed = int(rng.integers(0, 2**32)) if rng.random() < 0.5 else 0
        assert P.encode_move(seq, target, speed) == P.encode(P.Move(seq, target, speed))


def test_encode_ack_is_encode_of_the_message():
    rng = np.random.default_rng(1)
    for _ in range(2000):
        seq, acked_seq = (int(v) for v in rng.integers(0, 0x10000, 2))
        acked_type, code = (int(v) for v in rng.integers(0, 256, 2))
        assert P.encode_ack(seq, acked_type, acked_seq, code) == P.encode(P.Ack(seq, acked_type, acked_seq, code))


def test_direct_encoders_refuse_what_encode_refuses():
    for args in [(0x10000, (0, 0, 0, 0), 0), (1, (2**31, 0, 0, 0), 0), (1, (0, 0, 0), 0), (1, (0,) * 4, -1)]:
        with pytest.raises(P.ProtocolError):
            P.encode(P.Move(*args))
        with pytest.raises(P.ProtocolError):
            P.encode_move(*args)
    for args in [(-1, 3, 4, 0), (1, 256, 4, 0), (1, 3, 0x10000, 0), (1, 3, 4, 300)]:
        with pytest.raises(P.ProtocolError):
            P.encode(P.Ack(*args))
        with pytest.raises(P.ProtocolError):
            P.encode_ack(*args)

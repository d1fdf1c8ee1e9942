import io
import logging

from capture.status import Counters, Stats, StatusPrinter, format_status


class Tty(io.StringIO):
    def isatty(self):
        return True


def test_status_line_shows_what_matters():
    c = Counters(frames_written=300, dropped_camera=2, dropped_queue=1)
    line = format_status(10.04, c, 29.9, 500.0, 123.4, 81 * 10**9, 3, 1)
    for part in ("rec   10.0s", "frames   300", "29.9 fps", "drops 3", "enc   500 Hz", "queue 3/1",
                 "123.4 MB", "81.0 GB free"):
        assert part in line, (part, line)


def test_printer_updates_in_place_on_a_terminal_and_logs_otherwise(caplog):
    tty = Tty()
    p = StatusPrinter(tty)
    p.show("a")
    p.show("b")
    p.done()
    assert tty.getvalue() == "\ra\rb\n"
    caplog.set_level(logging.INFO, logger="capture.status")
    p = StatusPrinter(io.StringIO(), every=2)
    for s in "abcd":
        p.show(s)
    assert [r.getMessage() for r in caplog.records] == ["a", "c"]


def test_stats_are_thread_safe_counters():
    s = Stats()
    s.add("frames_written", 3)
    s.peak("frame_q_max", 5)
    s.peak("frame_q_max", 2)
    s.flag("GAP")
    snap = s.snapshot()
    assert (snap.frames_written, snap.frame_q_max, snap.sync_flags) == (3, 5, {"GAP": 1})

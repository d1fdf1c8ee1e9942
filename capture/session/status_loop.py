"""The status thread: the live status line, disk space, the controller's gaps and timeout."""

from __future__ import annotations

from capture import status as S
from capture.session.state import Session


def status_loop(sess: Session, printer: S.StatusPrinter) -> None:
    sess.register_thread("status")
    cfg, clock, rig = sess.cfg, sess.clock, sess.rig
    min_free = int(cfg.min_free_mb * 1e6)
    prev = sess.stats.snapshot()
    prev_t = clock.now_ns()
    prev_ctrl = dict(getattr(rig.controller, "stats", {}) or {})
    serial_gap = False
    gap_ns = int(cfg.gap_after_s * 1e9)
    tick = min(cfg.status_interval_s, cfg.gap_after_s / 4, 0.25)   # device checks: often
    # a driver that calls back with its events says them itself; else its counters are watched
    watched = () if hasattr(rig.controller, "subscribe_events") else \
        ("crc_errors", "gaps", "reconnects", "disconnects", "nacks", "errors")
    try:
        while not sess.encode_done.is_set():
            clock.sleep(tick)
            now = clock.now_ns()
            free = S.disk_free_bytes(cfg.out_dir)
            if now - prev_t >= cfg.status_interval_s * 1e9:
                c = sess.stats.snapshot()
                dt = max(1e-9, (now - prev_t) / 1e9)
                fps = (c.frames_written - prev.frames_written) / dt
                enc = (c.encoder_samples - prev.encoder_samples) / dt
                w = sess.writer
                mb = (w.bytes_written if w else 0) / 1e6
                printer.show(S.format_status((now - sess.t_start) / 1e9, c, fps, enc, mb, free,
                                             sess.frame_q.qsize(), sess.heavy_q.qsize()))
                prev, prev_t = c, now
            if sess.ending.is_set():
                continue
            if free < min_free:
                sess.event("error", "disk_full", f"{free / 1e6:.0f} MB free < {cfg.min_free_mb:.0f} MB")
                sess.request_stop(f"disk nearly full ({free / 1e6:.0f} MB free in {cfg.out_dir})")
            latest = sess.history.latest_ns()
            age = now - (latest if latest is not None else sess.t_start)
            if not serial_gap and age > gap_ns:
                serial_gap = True
                sess.event("error", "serial_gap", f"no encoder report for {age / 1e9:.2f} s")
            elif serial_gap and age <= gap_ns:
                serial_gap = False
                sess.event("warning", "serial_back", "encoder reports again")
            if age > cfg.device_timeout_s * 1e9:
                sess.event("error", "serial_timeout",
                           f"controller gone {age / 1e9:.1f} s > {cfg.device_timeout_s} s")
                sess.request_stop("controller lost")
            cur = dict(getattr(rig.controller, "stats", {}) or {})
            for key in watched:
                n = cur.get(key, 0) - prev_ctrl.get(key, 0)
                if isinstance(n, (int, float)) and n > 0:
                    sess.event("warning", f"serial_{key}", f"{int(n)} new {key} (total {cur.get(key)})")
            prev_ctrl = cur
    except BaseException as exc:
        sess.fail("status thread", exc)
    finally:
        printer.done()

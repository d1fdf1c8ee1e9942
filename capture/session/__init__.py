"""One capture session, cut into its phases and its threads (capture.daemon.record runs them).

Phases (phases.py), in order: check (before any device opens), open (devices, writer, first
encoder report), settle (both clock fits), header (metadata, attachments, calibration), run (the
threads below until the session ends), close (threads joined, last records, file finished).

Threads (each owns one job; queues between them are bounded, their depth and every drop counted):

  camera    camera.read() -> frame queue (full: the frame is dropped, counted, logged)
  serial    the controller's reader calls back per encoder report -> history + light queue
  program   streams the program's tendon targets to the controller at rate_hz
  encode    frame -> tendon state at mid-exposure (sync) -> JPEG / depth / sim truth -> write queue
  writer    the only owner of the MCAP file while the threads run
  status    live status line, disk space, device gaps and timeouts

The session window is [t_start, t_start + duration) on the host clock; the program starts at
t_start. Everything stops cleanly (file finished and renamed) on duration, Ctrl-C/SIGTERM, disk
nearly full, or a device gone longer than its timeout; a device gap is recorded in /rig/events.
"""

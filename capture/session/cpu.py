"""Per-thread CPU time of a session: the daemon's own threads apart from the simulated devices'."""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass, field

from capture.session.state import Session
from capture.status import thread_cpu_seconds

# driver threads that are the daemon's work (the sim's own threads, fake-d435/fake-controller, are not)
DRIVER_THREADS = ("realsense-reader", "motor-reader")
SIM_THREADS = ("fake-d435", "fake-controller")    # the simulated rig's devices (not the daemon)


@dataclass
class CpuStart:
    threads: dict[int, float] = field(default_factory=thread_cpu_seconds)
    main: float = field(default_factory=time.thread_time)
    process: float = field(default_factory=time.process_time)


@dataclass
class CpuUse:
    threads: dict[str, float]          # daemon thread name -> CPU seconds
    sim: dict[str, float]              # simulated devices' threads
    process: float


def cpu_use(sess: Session, start: CpuStart) -> CpuUse:
    """Pipeline threads measured themselves; driver threads (alive until rig.close) and the
    serial callback's thread through psutil; the sim's own threads apart."""
    cpu0, cpu1 = start.threads, thread_cpu_seconds()
    thread_cpu = dict(sess.thread_cpu)
    thread_cpu["main"] = time.thread_time() - start.main
    seen = {sess.thread_ids[n] for n in thread_cpu if n in sess.thread_ids}
    for th in threading.enumerate():
        if th.name in DRIVER_THREADS and th.native_id is not None and th.native_id not in seen:
            thread_cpu[th.name] = cpu1.get(th.native_id, 0.0) - cpu0.get(th.native_id, 0.0)
            seen.add(th.native_id)
    sim_cpu = {th.name: cpu1.get(th.native_id, 0.0) - cpu0.get(th.native_id, 0.0)
               for th in threading.enumerate() if th.name in SIM_THREADS and th.native_id is not None}
    tid = sess.thread_ids.get("serial")
    if tid is not None and tid not in seen:
        thread_cpu["serial"] = cpu1.get(tid, 0.0) - cpu0.get(tid, 0.0)
    return CpuUse(threads=thread_cpu, sim=sim_cpu, process=time.process_time() - start.process)

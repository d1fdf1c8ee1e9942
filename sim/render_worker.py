"""The simulated camera's rendering in a process of its own.

On the rig the D435 forms its images on its own silicon; on the simulated rig the renderer
(~5 ms of CPU a frame) would otherwise share one interpreter with the daemon it feeds, the fake
controller and both drivers, and take turns with them for the interpreter lock. `ProcessWorld`
keeps everything but the pixels here (the motors the fake controller drives, the hysteresis
integrated along their history, the truth calibration: the SimWorld itself) and has a twin
SimWorld in a child process solve and render each tendon state: `observe(t)` is
`world.tendon_state(t)` here and `twin.snapshot(q_motor, q_eff, t)` there, the very calls
`SimWorld.observe` makes, so the frames are the same (the statics' warm start aside: its
Newton iterations converge to the same shape within ~1e-12 m).

Colour and depth come back through shared memory, the truth pickled over a pipe. One request is
in flight at a time (observations are serialised in SimWorld too). A child that dies makes
`observe` raise `RenderWorkerError` naming its exit code; `close()` ends it (it is a daemon
process as well, so it never outlives the session).
"""

from __future__ import annotations

import logging
import os
import socket
import subprocess
import sys
import threading
from multiprocessing import shared_memory
from multiprocessing.connection import Connection
from typing import Any

import numpy as np

log = logging.getLogger(__name__)

START_TIMEOUT_S = 120.0      # a cold numba cache compiles the kernels in the child (~20 s here)
REPLY_TIMEOUT_S = 60.0


class RenderWorkerError(RuntimeError):
    """The render process failed, exited or did not answer."""


def _serve(conn: Any) -> None:
    """Child process: build the twin world, then render (t, q_motor, q_eff) requests."""
    from sim.world import SimWorld
    from tdcr.clock import HostClock

    config, shm_names, (h, w) = conn.recv()
    shm_c = shared_memory.SharedMemory(name=shm_names[0])
    shm_d = shared_memory.SharedMemory(name=shm_names[1])
    from multiprocessing import resource_tracker
    for shm in (shm_c, shm_d):      # the parent owns them (Python < 3.13 would unlink them at our exit)
        resource_tracker.unregister(shm._name, "shared_memory")  # type: ignore[attr-defined]
    try:
        color = np.ndarray((h, w, 3), np.uint8, buffer=shm_c.buf)
        depth = np.ndarray((h, w), np.uint16, buffer=shm_d.buf)
        try:
            world = SimWorld(config, HostClock())
            world.snapshot(np.zeros(4))                 # compile/load the kernels before frames
        except BaseException as exc:                    # say why instead of vanishing
            conn.send(("error", f"{type(exc).__name__}: {exc}"))
            return
        conn.send(("ready", None))
        while True:
            try:
                req = conn.recv()
            except EOFError:
                return
            if req is None:
                return
            kind = req[0]
            try:
                if kind == "observe":
                    _, t_ns, q_motor, q_eff = req
                    obs = world.snapshot(q_motor, q_eff, t_ns=int(t_ns))
                    color[...] = obs.color
                    depth[...] = obs.depth
                    truth = obs.truth
                    del obs                 # the renderer reuses its buffers once nobody holds them
                    conn.send(("ok", truth))
                elif kind == "boards":
                    world.set_boards(req[1])
                    conn.send(("ok", None))
                else:
                    conn.send(("error", f"unknown request {kind!r}"))
            except Exception as exc:
                log.exception("render worker: %s failed", kind)
                conn.send(("error", f"{type(exc).__name__}: {exc}"))
    finally:
        shm_c.close()
        shm_d.close()


class ProcessWorld:
    """A SimWorld whose frames render in a child process; every other attribute is the world's."""

    def __init__(self, world: Any) -> None:
        self.world = world
        intr = world.camera.intrinsics()
        self._shape = (int(intr.height), int(intr.width))
        h, w = self._shape
        self._shm_c = shared_memory.SharedMemory(create=True, size=h * w * 3)
        self._shm_d = shared_memory.SharedMemory(create=True, size=h * w * 2)
        self._color = np.ndarray((h, w, 3), np.uint8, buffer=self._shm_c.buf)
        self._depth = np.ndarray((h, w), np.uint16, buffer=self._shm_d.buf)
        # a fresh interpreter (not fork: the parent runs librealsense and driver threads; not
        # multiprocessing's spawn: it re-imports the caller's __main__), talking over a socket
        parent_sock, child_sock = socket.socketpair()
        env = dict(os.environ, PYTHONPATH=os.pathsep.join(p for p in sys.path if p))
        self._proc = subprocess.Popen([sys.executable, "-m", "sim.render_worker", str(child_sock.fileno())],
                                      pass_fds=(child_sock.fileno(),), env=env, stdin=subprocess.DEVNULL)
        child_sock.close()
        self._conn = Connection(parent_sock.detach())
        self._conn.send((world.config, (self._shm_c.name, self._shm_d.name), self._shape))
        self._lock = threading.Lock()
        self._ready = False
        self._closed = False

    def __getattr__(self, name: str) -> Any:
        return getattr(self.world, name)

    # ------------------------------------------------------------ requests
    def _exited(self) -> RenderWorkerError:
        try:
            code = self._proc.wait(2.0)
        except subprocess.TimeoutExpired:
            code = None
        return RenderWorkerError(f"render process exited (code {code})")

    def _send(self, msg: Any) -> None:
        try:
            self._conn.send(msg)
        except OSError:
            raise self._exited() from None

    def _reply(self, timeout_s: float) -> Any:
        try:
            if not self._conn.poll(timeout_s):
                code = self._proc.poll()
                what = "did not answer" if code is None else f"exited with code {code}"
                raise RenderWorkerError(f"render process {what} within {timeout_s:.0f} s")
            status, payload = self._conn.recv()
        except (EOFError, OSError):
            raise self._exited() from None
        if status == "error":
            raise RenderWorkerError(f"render process: {payload}")
        return payload

    def wait_ready(self, timeout_s: float = START_TIMEOUT_S) -> None:
        """Block until the child has built its world (called by the first request anyway)."""
        with self._lock:
            self._wait_ready_locked(timeout_s)

    def _wait_ready_locked(self, timeout_s: float) -> None:
        if self._closed:
            raise RenderWorkerError("render process is closed")
        if not self._ready:
            self._reply(timeout_s)
            self._ready = True

    def observe(self, t_ns: int) -> tuple[np.ndarray, np.ndarray, Any]:
        """(colour, depth, truth) for the instant t_ns, as SimWorld.observe gives them."""
        with self._lock:
            self._wait_ready_locked(START_TIMEOUT_S)
            q_motor, q_eff = self.world.tendon_state(int(t_ns))
            self._send(("observe", int(t_ns), np.asarray(q_motor, float), np.asarray(q_eff, float)))
            truth = self._reply(REPLY_TIMEOUT_S)
            return self._color.copy(), self._depth.copy(), truth

    def set_boards(self, boards) -> None:
        with self._lock:
            self._wait_ready_locked(START_TIMEOUT_S)
            self.world.set_boards(boards)
            self._send(("boards", list(boards)))
            self._reply(REPLY_TIMEOUT_S)

    def close(self) -> None:
        with self._lock:
            if self._closed:
                return
            self._closed = True
            try:
                self._conn.send(None)
            except (OSError, ValueError):
                pass
            try:
                self._proc.wait(5.0)
            except subprocess.TimeoutExpired:
                self._proc.kill()
                self._proc.wait(2.0)
            self._conn.close()
            del self._color, self._depth
            for shm in (self._shm_c, self._shm_d):
                shm.close()
                shm.unlink()

    def __enter__(self) -> "ProcessWorld":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def main(argv: list[str] | None = None) -> int:
    """`python -m sim.render_worker FD`: the child's side (started by ProcessWorld)."""
    argv = sys.argv[1:] if argv is None else argv
    if len(argv) != 1 or not argv[0].isdigit():
        print("usage: python -m sim.render_worker FD  (started by sim.render_worker.ProcessWorld)", file=sys.stderr)
        return 2
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s sim-render: %(message)s")
    _serve(Connection(int(argv[0])))
    return 0


__all__ = ["ProcessWorld", "RenderWorkerError"]

if __name__ == "__main__":
    sys.exit(main())

"""sim.render_worker: frames rendered in a child process are the in-process frames."""

import numpy as np
import pytest

from sim.render_worker import ProcessWorld, RenderWorkerError
from sim.world import SimWorld, WorldConfig
from tdcr.clock import ManualClock

T0 = 10**18


@pytest.fixture(scope="module")
def worlds():
    cfg = WorldConfig(load="fe2")
    local = SimWorld(cfg, ManualClock(T0))
    remote = ProcessWorld(SimWorld(cfg, ManualClock(T0)))
    remote.wait_ready()
    yield local, remote
    remote.close()


def test_frames_and_truth_equal_the_in_process_world(worlds):
    local, remote = worlds
    for w in (local, remote):
        w.motors.command([0.004, 0.0, 0.0, 0.0015])
    for i in range(1, 13):
        t = T0 + i * 33_333_333
        a = local.observe(t)
        color, depth, truth = remote.observe(t)
        assert np.array_equal(a.color, color) and np.array_equal(a.depth, depth), i
        # same tendon state; the twin's statics warm start differs, its shape by < 1e-9 m
        assert np.array_equal(a.truth.q_effective, truth.q_effective)
        assert np.abs(a.truth.markers_base - truth.markers_base).max() < 1e-9
    assert remote.motors is remote.world.motors          # everything else is the local world's


def test_a_dead_render_process_is_an_error_naming_it():
    w = ProcessWorld(SimWorld(WorldConfig(), ManualClock(T0)))
    try:
        w.wait_ready()
        w._proc.kill()
        w._proc.wait(5)
        with pytest.raises(RenderWorkerError, match="render process"):
            w.observe(T0 + 33_333_333)
    finally:
        w.close()

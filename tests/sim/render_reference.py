"""Whole-world reference comparison of two source trees (a developer tool, not a test).

    git archive <rev> | tar -x -C /tmp/world-ref
    python tests/sim/render_reference.py dump /tmp/world-ref /tmp/ref.npz
    python tests/sim/render_reference.py dump . /tmp/new.npz
    python tests/sim/render_reference.py compare /tmp/ref.npz /tmp/new.npz
    python tests/sim/render_reference.py dump-long /tmp/world-ref /tmp/ref-long.npz    (and compare)

`dump` runs, from the tree given, 300 frames at 30 fps of `sim.checks.trajectory` (bends to 60
degrees in turning directions) for each load (free, fe1, fe2, fe3) through the motors and
hysteresis, plus a late frame, a snapshot, three frames with a board and three after it; it
stores a hash of every frame (colour, depth, the noiseless render, labels, coverage stats, every
Truth field and the serialised message) and full arrays of every 6th. The observations of those
are kept to the end and hashed again (a reused buffer must not change what was handed out); the
others are dropped, as the fake camera does. `compare` prints every difference with its size.
The fast checks of the same properties are in tests/sim/test_sim_render_speed.py.
"""

from __future__ import annotations

import hashlib
import os
import sys

import numpy as np

FIELDS = ["markers_base", "markers_camera", "backbone_at_markers_base", "backbone_base", "backbone_s",
          "q_motor", "q_effective", "tension", "marker_visible", "backbone_at_markers_camera",
          "base_T_camera", "marker_pixels", "marker_visible_fraction", "marker_centroids"]


def _digest(arrays) -> np.ndarray:
    h = hashlib.sha256()
    for a in arrays:
        h.update(np.ascontiguousarray(a).tobytes())
    return np.frombuffer(h.digest(), np.uint8)


def dump(root: str, out: str) -> None:
    sys.path.insert(0, root)
    from sim.checks import trajectory
    from sim.render import Board
    from sim.world import SimWorld, WorldConfig
    from tdcr.clock import ManualClock
    import sim

    if not os.path.abspath(sim.__file__).startswith(os.path.abspath(root)):
        raise SystemExit(f"sim imported from {sim.__file__}, not from {root}")
    res: dict[str, np.ndarray] = {}
    kept = []
    for load in ("free", "fe1", "fe2", "fe3"):
        clock = ManualClock(t0=10**18)
        w = SimWorld(WorldConfig(load=load, seed=7), clock)
        qs = trajectory(w.robot, 300, 30.0)
        for i, q in enumerate(qs):
            w.motors.command(q)
            clock.sleep(1 / 30)
            o = w.observe(clock.now_ns())
            _put(res, f"{load}/{i}", o, i % 6 == 0)
            if i % 6 == 0:
                kept.append(o)
            del o
            if i == 100:
                _put(res, f"{load}/late", w.observe(clock.now_ns() - 50_000_000), True)
                _put(res, f"{load}/snap", w.snapshot(qs[50], t_ns=5), True)
        tex = np.random.default_rng(0).integers(40, 220, (32, 48, 3)).astype(np.uint8)
        cTb = np.eye(4)
        cTb[:3, 3] = [0.02, 0.03, 0.30]
        w.set_boards([Board(tex, (0.06, 0.04), w.camera.world_T_camera @ cTb)])
        for i in range(3):
            w.motors.command(qs[-1] * (1 - 0.2 * i))
            clock.sleep(1 / 30)
            _put(res, f"{load}/board{i}", w.observe(clock.now_ns()), True)
        w.set_boards([])
        for i in range(3):
            w.motors.command(qs[-1] * 0.3 * i)
            clock.sleep(1 / 30)
            _put(res, f"{load}/after{i}", w.observe(clock.now_ns()), True)
    for j, o in enumerate(kept):
        res[f"kept/{j}"] = _kept(o)
    np.savez(out, **res)
    print(f"{out}: {sum(k.endswith('/hash') for k in res)} frames")


def dump_long(root: str, out: str) -> None:
    """The fake camera's path over programs/cycles.yaml (879 frames at 30 fps, free and fe1: bends
    to +-60 deg, dwells at rest where frames repeat the last one), commands at the program's 50 Hz
    like the fake controller; every 9th observation is kept to the end (held buffers: the next
    frame must draw into fresh ones), every 97th frame is also asked again late and as a
    snapshot. Hashes as `dump`, full arrays of every 50th frame."""
    sys.path.insert(0, root)
    from capture.program import load_program
    from sim.world import SimWorld, WorldConfig
    from tdcr.clock import ManualClock
    import sim

    if not os.path.abspath(sim.__file__).startswith(os.path.abspath(root)):
        raise SystemExit(f"sim imported from {sim.__file__}, not from {root}")
    res: dict[str, np.ndarray] = {}
    prog = load_program(os.path.join(root, "programs", "cycles.yaml"))
    kept = []
    rest = 0
    for load in ("free", "fe1"):
        clock = ManualClock(t0=10**18)
        w = SimWorld(WorldConfig(load=load, seed=11), clock)
        traj = prog.compile(float(w.robot.tendon_offset))
        n = int(traj.duration_s * 30)
        t_cmd = 0.0
        last_id = None
        for i in range(n):
            t = (i + 1) / 30
            while t_cmd <= t:                       # the program's 50 Hz tendon targets
                w.motors.command(traj.q_at(t_cmd))
                t_cmd += 1 / prog.rate_hz
            clock.sleep(1 / 30)
            o = w.observe(clock.now_ns())
            rest += o.frame.render_id == last_id
            last_id = o.frame.render_id
            _put(res, f"{load}/{i}", o, i % 50 == 0)
            if i % 9 == 0:
                kept.append(o)
            del o
            if i % 97 == 96:
                _put(res, f"{load}/late{i}", w.observe(clock.now_ns() - 40_000_000), True)
                _put(res, f"{load}/snap{i}", w.snapshot(traj.q_at(t / 2), t_ns=i), True)
    for j, o in enumerate(kept):
        res[f"kept/{j}"] = _kept(o)
    np.savez(out, **res)
    n_frames = sum(k.endswith('/hash') for k in res)
    print(f"{out}: {n_frames} frames, {rest} of them at rest (the last frame's buffers again)")


def _put(res, key, obs, full):
    """One observation: its hash always, its arrays too when `full`."""
    tr = obs.truth
    f = obs.frame
    msg = tr.to_message().SerializeToString()
    res[key + "/hash"] = _digest([obs.color, obs.depth, f.color, f.depth_m, f.pid, f.labels(), f.stats]
                                 + [getattr(tr, n) for n in FIELDS] + [np.frombuffer(msg, np.uint8)])
    if full:
        for name, a in (("color", obs.color), ("depth", obs.depth), ("fcolor", f.color), ("fdepth", f.depth_m),
                        ("labels", f.labels()), ("stats", f.stats), ("msg", np.frombuffer(msg, np.uint8)),
                        ("meta", np.array([tr.timestamp, tr.frame_number]))):
            res[f"{key}/{name}"] = a
        for n in FIELDS:
            res[f"{key}/t_{n}"] = np.asarray(getattr(tr, n))


def _kept(o) -> np.ndarray:
    """A held observation's images, hashed at the end of the run (buffers must not be reused)."""
    return _digest([o.color, o.depth, o.frame.color, o.frame.depth_m, o.frame.pid, o.frame.labels()])


def compare(path_a: str, path_b: str) -> int:
    a, b = np.load(path_a), np.load(path_b)
    if set(a.files) != set(b.files):
        print("different keys:", sorted(set(a.files) ^ set(b.files))[:20])
        return 1
    bad = [k for k in a.files if (k.endswith("/hash") or k.startswith("kept/")) and not np.array_equal(a[k], b[k])]
    print(f"frames {sum(k.endswith('/hash') for k in a.files)}, hash mismatches {len(bad)} {bad[:10]}")
    for k in a.files:
        if k.endswith("/hash") or k.startswith("kept/"):
            continue
        x, y = a[k], b[k]
        if x.shape != y.shape:
            print("shape", k, x.shape, y.shape)
        elif not np.array_equal(x, y, equal_nan=x.dtype.kind == "f"):
            d = np.abs(x.astype(float) - y.astype(float))
            print(f"{k}: max |diff| {np.nanmax(d):.3g} on {int((d > 0).sum())} of {x.size}")
    return 1 if bad else 0


if __name__ == "__main__":
    if len(sys.argv) == 4 and sys.argv[1] == "dump":
        dump(sys.argv[2], sys.argv[3])
    elif len(sys.argv) == 4 and sys.argv[1] == "dump-long":
        dump_long(sys.argv[2], sys.argv[3])
    elif len(sys.argv) == 4 and sys.argv[1] == "compare":
        sys.exit(compare(sys.argv[2], sys.argv[3]))
    else:
        sys.exit(__doc__)

"""`tdcr calibrate`: a rig's file built step by step from folders of images, and clear failures."""

import json

import cv2
import numpy as np
import pytest

from fixtures.calib_truth import SIZE, TRUE_DIST, TRUE_K
from calibration.cli import main
from calibration.extrinsics import pose_difference
from calibration.synth import look_at_pose, render_board
from tdcr.calibration_file import load_calibration


def test_intrinsics_then_extrinsics_and_depth(chessboard_folder, tmp_path, rays, charuco, capsys):
    cal_path = tmp_path / "rig.json"
    rc = main(["intrinsics", "--images", str(chessboard_folder), "--board", "chessboard",
               "--cols", "9", "--rows", "6", "--square", "0.024", "--cal", str(cal_path),
               "--rig-id", "bench-1", "--no-progress"])
    assert rc == 0
    out = json.loads(capsys.readouterr().out)
    assert out["reproj_rms_px"] < 0.3
    cal = load_calibration(cal_path)
    assert cal.rig_id == "bench-1" and abs(cal.intrinsics.fx / TRUE_K[0, 0] - 1) < 0.005

    # the board on a fixture at a known pose in the base frame; the camera sees it frontally
    base_T_board = np.eye(4)
    base_T_board[:3, :3] = [[1, 0, 0], [0, 0, 1], [0, -1, 0]]
    base_T_board[:3, 3] = [-0.105, 0.02, 0.13]
    cam_T_board = look_at_pose(charuco, 0.34, 12.0, -8.0, 2.0)
    base_T_cam = base_T_board @ np.linalg.inv(cam_T_board)
    frames = tmp_path / "mounted"
    frames.mkdir()
    rng = np.random.default_rng(5)
    bias = 0.0021
    for i in range(3):
        grey, z = render_board(charuco, TRUE_K, TRUE_DIST, SIZE, cam_T_board, rng=rng, rays=rays)
        cv2.imwrite(str(frames / f"f{i}.png"), grey)
        meas = z + bias + rng.normal(0, 0.0004, z.shape)
        raw = np.where(np.isfinite(meas), np.round(meas / 1e-4), 0).astype(np.uint16)
        cv2.imwrite(str(frames / f"f{i}.depth.png"), raw)
    pose_file = tmp_path / "fixture.json"
    pose_file.write_text(json.dumps({"base_T_board": base_T_board.tolist()}))
    assert main(["extrinsics", "--images", str(frames), "--board-pose", str(pose_file),
                 "--cal", str(cal_path)]) == 0
    assert main(["depth", "--images", str(frames), "--depth-unit", "1e-4", "--cal", str(cal_path)]) == 0
    cal2 = load_calibration(cal_path)
    assert cal2.intrinsics == cal.intrinsics and cal2.id != cal.id
    dt, dr = pose_difference(cal2.extrinsics.matrix(), base_T_cam)
    assert dt < 1e-3 and dr < 0.2
    assert abs(cal2.depth.depth_bias_m - bias) < 5e-4
    assert main(["show", str(cal_path)]) == 0

    # the day's check: the same scene fits; a fixture that moved 3 mm does not
    capsys.readouterr()
    assert main(["check", "--images", str(frames), "--board-pose", str(pose_file), "--cal", str(cal_path)]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["ok"] and report["extrinsic_shift_mm"] < 0.1 and abs(report["depth_bias_change_mm"]) < 0.1
    moved = base_T_board.copy()
    moved[0, 3] += 0.003
    pose_file.write_text(json.dumps({"base_T_board": moved.tolist()}))
    assert main(["check", "--images", str(frames), "--board-pose", str(pose_file), "--cal", str(cal_path)]) == 1
    assert "no longer fits" in capsys.readouterr().err


def test_cli_errors_exit_nonzero_with_the_reason(tmp_path, capsys):
    bad = tmp_path / "old.json"
    bad.write_text(json.dumps({"schema_version": 0, "rig_id": "x", "created_ns": 0}))
    assert main(["show", str(bad)]) == 1
    assert "schema_version" in capsys.readouterr().err
    assert main(["extrinsics", "--images", str(tmp_path), "--board-pose", "p.json",
                 "--cal", str(tmp_path / "new.json")]) == 1
    assert "--rig-id" in capsys.readouterr().err
    csvf = tmp_path / "enc.csv"
    csvf.write_text("counts1,counts2,counts3,counts4,q1,q2,q3,q4\n1,2,3,x,0,0,0,0\n")
    assert main(["encoders", "--samples", str(csvf), "--cal", str(tmp_path / "n.json"), "--rig-id", "r"]) == 1
    assert "line 2, column 'counts4'" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["--help"])


def test_extrinsics_from_marker_points(tmp_path):
    rng = np.random.default_rng(4)
    T = np.eye(4)
    T[:3, :3] = [[0, 0, 1], [-1, 0, 0], [0, -1, 0]]
    T[:3, 3] = [-0.34, 0.0, 0.05]
    cam = rng.uniform(-0.05, 0.05, (10, 3)) + [0, 0, 0.34]
    base = cam @ T[:3, :3].T + T[:3, 3]
    f = tmp_path / "points.csv"
    f.write_text("cam_x,cam_y,cam_z,base_x,base_y,base_z\n"
                 + "\n".join(",".join(f"{v:.6f}" for v in np.r_[c, b]) for c, b in zip(cam, base)))
    cal_path = tmp_path / "cal.json"
    assert main(["extrinsics-markers", "--points", str(f), "--cal", str(cal_path), "--rig-id", "r"]) == 0
    ext = load_calibration(cal_path).extrinsics
    assert ext.method == "markers_kabsch"
    dt, dr = pose_difference(ext.matrix(), T)
    assert dt < 1e-4 and dr < 0.01


def test_encoders_clock_and_markers_steps(tmp_path):
    cal_path = str(tmp_path / "cal.json")
    rng = np.random.default_rng(6)
    q = rng.uniform(-0.008, 0.008, (12, 4))
    counts = np.round(np.array([50, 0, -20, 7]) + np.array([1, 1, -1, 1]) * 150_000.0 * q)
    rows = ["counts1,counts2,counts3,counts4,q1,q2,q3,q4"]
    rows += [",".join(f"{v:g}" for v in np.r_[c, qq]) for c, qq in zip(counts, q)]
    (tmp_path / "enc.csv").write_text("\n".join(rows))
    assert main(["encoders", "--samples", str(tmp_path / "enc.csv"), "--cal", cal_path, "--rig-id", "r"]) == 0
    send = 1_797_000_000_000_000_000 + np.arange(60) * 100_000_000
    rtt = 200_000 + rng.integers(0, 400_000, 60)
    mcu = (send + rtt // 2 - send[0]) // 1000 + 123_456
    (tmp_path / "ping.csv").write_text("host_send_ns,host_recv_ns,mcu_time_us\n" + "\n".join(
        f"{s},{s + r},{m}" for s, r, m in zip(send, rtt, mcu)))
    assert main(["clock", "--exchanges", str(tmp_path / "ping.csv"), "--cal", cal_path]) == 0
    cal = load_calibration(cal_path)
    assert cal.encoders.sign == (1, 1, -1, 1) and cal.encoders.zero_counts == (50, 0, -20, 7)
    assert abs(cal.clock.to_clock_model().to_host_ns(int(mcu[30])) - (send[30] + rtt[30] // 2)) < 300_000

    # marker colours from frames of the straight simulated robot, seen with a known calibration
    world_mod = pytest.importorskip("sim.world")
    from tdcr.calibration_file import ExtrinsicsCal, IntrinsicsCal, save_calibration

    world = world_mod.SimWorld(world_mod.WorldConfig())
    frames = tmp_path / "straight"
    frames.mkdir()
    for i in range(2):
        obs = world.snapshot(np.zeros(4), t_ns=i + 1)
        cv2.imwrite(str(frames / f"s{i}.png"), cv2.cvtColor(obs.color, cv2.COLOR_RGB2BGR))
    save_calibration(cal.with_(intrinsics=IntrinsicsCal.from_intrinsics(world.camera.intrinsics()),
                               extrinsics=ExtrinsicsCal.from_matrix(world.base_T_camera)), cal_path)
    (tmp_path / "robot.json").write_text(json.dumps(world.robot.to_dict()))
    assert main(["markers", "--images", str(frames), "--robot", str(tmp_path / "robot.json"),
                 "--cal", cal_path]) == 0
    mk = load_calibration(cal_path).markers
    assert mk.n_frames == 2 and mk.separation["markers_found"] == 1.0 and mk.separation["fpr"] < 1e-4

"""Calibrate the simulated rig through its own renderer, against a truth the code does not see.

What a lab does, done on the simulated rig: wave a ChArUco board in front of the fixed camera
(intrinsics), mount it at its known pose behind the straight robot (extrinsics; the same frames'
depth gives the depth bias, and the waved views' depth the scale), and grab a few frames of the
straight robot (marker colours). Images come from `sim.render.Renderer` (the same renderer the
fake D435 shows), so the calibration code sees pixels and depth units, never the SimCamera's
fields; `calibration_errors` compares the result with those fields afterwards.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np
from tdcr.progress import bar as progress_bar

from calibration.boards import BoardSpec
from calibration.depth import DepthConfig, calibrate_depth
from calibration.extrinsics import (
    ExtrinsicsConfig, board_pose, extrinsics_from_board, pose_difference,
)
from calibration.intrinsics import IntrinsicsConfig, View, calibrate_views
from calibration.markers import MarkerConfig, fit_marker_colours
from calibration.model import (
    Calibration, CalibrationError, IntrinsicsCal, invert_transform, new_calibration,
    save_calibration,
)
from calibration.synth import random_views

log = logging.getLogger(__name__)

DEFAULT_BOARD = BoardSpec("charuco", 11, 8, 0.02, 0.015, "5X5_100")   # 220 x 160 mm


def mount_pose(spec: BoardSpec = DEFAULT_BOARD, facing_deg: float = 90.0, behind_m: float = 0.02,
               top_m: float = 0.125) -> np.ndarray:
    """base_T_board of the calibration fixture: the board upright, centred on the backbone axis,
    `behind_m` behind it, its printed face towards the camera side. facing_deg: the azimuth
    (about base z, from x) of the side the camera is on; the fixture has four slots, so it is
    rounded to a multiple of 90 degrees (a design pose, not a measured one)."""
    az = np.radians(90.0 * round(facing_deg / 90.0))
    toward = np.array([np.cos(az), np.sin(az), 0.0])       # from the base to the camera side
    w, _ = spec.size_m
    bz = -toward                                            # into the board, away from the camera
    by = np.array([0.0, 0.0, -1.0])                         # rows downwards
    bx = np.cross(by, bz)                                   # so that bx x by = bz
    T = np.eye(4)
    T[:3, 0], T[:3, 1], T[:3, 2] = bx, by, bz
    T[:3, 3] = bz * behind_m - bx * w / 2 + np.array([0.0, 0.0, top_m])
    return T


def camera_side_deg(camera: Any, world_T_base: np.ndarray) -> float:
    """Azimuth of the camera's position seen from the base (only its quadrant is used)."""
    p = (invert_transform(world_T_base) @ np.asarray(camera.world_T_camera, float))[:3, 3]
    return float(np.degrees(np.arctan2(p[1], p[0])))


@dataclass(frozen=True)
class SimCalibrationConfig:
    board: BoardSpec = DEFAULT_BOARD
    n_intrinsic_views: int = 16
    n_mount_frames: int = 3
    n_marker_frames: int = 3
    base_T_board: np.ndarray | None = None        # None: mount_pose(board)
    view_distance_m: tuple[float, float] = (0.18, 0.32)
    seed: int = 0
    rig_id: str = "sim"
    intrinsics: IntrinsicsConfig = field(default_factory=IntrinsicsConfig)
    extrinsics: ExtrinsicsConfig = field(default_factory=ExtrinsicsConfig)
    depth: DepthConfig = field(default_factory=DepthConfig)
    markers: MarkerConfig = field(default_factory=MarkerConfig)
    through_driver: bool = False       # views through the fake D435 + RealSense driver (slower)
    controller: bool = True            # also encoders + clock through the fake controller (~12 s)
    fake_controller: Any = None        # capture.motors.fake_controller.FakeControllerConfig (None:
                                       # the default, the one `tdcr capture` simulates)
    progress: bool = True


def _parts(world_config: Any) -> tuple[Any, np.ndarray, Any]:
    """(SimCamera, world_T_base, robot config or None) of a world config or a bare SimCamera."""
    camera = getattr(world_config, "camera", world_config)
    if not hasattr(camera, "world_T_camera") or not hasattr(camera, "intrinsics"):
        raise CalibrationError(f"simulated rig: {type(world_config).__name__} has no SimCamera")
    wTb = getattr(world_config, "world_T_base", None)
    wTb = np.eye(4) if wTb is None else np.asarray(wTb, float).reshape(4, 4)
    return camera, wTb, getattr(world_config, "robot", None)


def board_texture(spec: BoardSpec, px_per_square: int = 64, margin_squares: float = 1.0):
    """(RGB texture with a white margin, its metric size, pattern-origin offset in the texture)."""
    tex = spec.texture(px_per_square)
    m = int(round(margin_squares * px_per_square))
    tex = np.pad(tex, m, constant_values=255)
    rgb = np.repeat(tex[:, :, None], 3, axis=2)
    s = spec.square_m / px_per_square
    return rgb, (tex.shape[1] * s, tex.shape[0] * s), m * s


def _boards_at(texture: np.ndarray, size_m, offset_m, world_T_board: np.ndarray | None) -> list:
    """The board texture placed at a pattern pose (none: an empty view)."""
    from sim.render import Board

    if world_T_board is None:
        return []
    # the texture's corner sits one margin up-left of the pattern origin
    shift = np.eye(4)
    shift[:2, 3] = -np.asarray(offset_m)
    return [Board(texture, size_m, world_T_board @ shift)]


class BoardRenderer:
    """Renders the rig's camera view of a board at given world poses (colour RGB + raw depth)."""

    def __init__(self, camera: Any, spec: BoardSpec, seed: int = 0,
                 scene_prims: Callable[[], np.ndarray] | None = None, static_prims=None) -> None:
        from sim.render import Renderer

        self.camera = camera
        self.spec = spec
        self.renderer = Renderer(camera, static_prims=static_prims, seed=seed)
        self.table_z_m = float(self.renderer.options.table_z_m)
        self.texture, self.size_m, self.offset_m = board_texture(spec)
        self.rng = np.random.default_rng([seed, 11])
        self.scene_prims = scene_prims

    def render(self, world_T_board: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
        from sim import raycast

        boards = _boards_at(self.texture, self.size_m, self.offset_m, world_T_board)
        prims = self.scene_prims() if self.scene_prims is not None else raycast.empty_prims(0)
        frame = self.renderer.render(prims, boards)
        return self.renderer.sensor(frame, self.rng)


class WorldBoardRenderer:
    """The same views through a whole simulated world (sim.world.SimWorld): robot, mount, table
    and backdrop are in the picture, the robot held straight (motors at zero, no load)."""

    def __init__(self, world_config: Any, spec: BoardSpec, host_clock=None) -> None:
        import dataclasses

        from sim.world import SimWorld

        self.spec = spec
        free = dataclasses.replace(world_config, load="free", boards=())
        self.world = SimWorld(free, host_clock)
        self.table_z_m = float(free.render.table_z_m)
        self.texture, self.size_m, self.offset_m = board_texture(spec)
        self._t = 0

    def render(self, world_T_board: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
        boards = _boards_at(self.texture, self.size_m, self.offset_m, world_T_board)
        self.world.set_boards(boards)
        self._t += 33_333_333                 # a new instant: fresh sensor noise per frame
        obs = self.world.snapshot(np.zeros(4), t_ns=self._t)
        return obs.color, obs.depth


class DriverBoardRenderer(WorldBoardRenderer):
    """The same world seen through the fake D435 and the real RealSense driver (sensors, syncer,
    align, clock mapping), as `tdcr capture` sees it: each view is the first frame exposed after
    the board was put in place. The depth unit is the one the driver reports."""

    def __init__(self, world_config: Any, spec: BoardSpec, host_clock=None) -> None:
        from capture.cameras.base import CameraConfig
        from capture.cameras.fake_d435 import FakeD435, FakeD435Config
        from capture.cameras.realsense import RealSenseCamera

        super().__init__(world_config, spec, host_clock)
        clock = self.world.clock
        # a static scene: the slowest D435 mode, and a renderer allowed to lag (a board view
        # renders slower than 1/fps on a busy machine; the frames just come late). Late, not
        # lost: with the fake's default cut-off (two frame periods) a machine loaded enough to
        # take over 1/3 s a board frame lost every frame, and the calibration never got a view
        cfg = CameraConfig(fps=6, stall_timeout_s=10.0)
        self.world.snapshot(np.zeros(4))       # compile and warm the world before it streams
        self.fake = FakeD435(self.world, clock, cfg, FakeD435Config(max_lag_frames=None, max_late_s=30.0))
        self.camera = RealSenseCamera(cfg, clock, device=self.fake)
        self.camera.open()
        self.clock = clock

    def depth_scale(self) -> float:
        return float(self.camera.depth_scale())

    def render(self, world_T_board: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
        from calibration.live import collect_frames
        boards = _boards_at(self.texture, self.size_m, self.offset_m, world_T_board)
        self.world.set_boards(boards)
        placed = self.clock.now_ns() + int(0.05e9)        # frames exposed after this show it
        frame, _ = collect_frames(self.camera, 1, static=True, every=1, after_ns=placed,
                                  timeout_s=60.0, progress=False)[0]
        return frame.color, frame.depth

    def close(self) -> None:
        self.camera.close()


def _held_views(spec: BoardSpec, config: SimCalibrationConfig, rng: np.random.Generator,
                camera: Any, world_T_base: np.ndarray, rend: Any) -> list[np.ndarray]:
    """Board poses (camera_T_board) a person could hold: the sheet above the table and wholly
    between the camera and the robot, so nothing of the rig cuts through it."""
    wTc = np.asarray(camera.world_T_camera, float)
    cam_in_base = (invert_transform(world_T_base) @ wTc)[:3, 3]
    robot_dist = float(np.linalg.norm(cam_in_base[:2]))     # camera to the backbone axis
    table_z = float(rend.table_z_m) if hasattr(rend, "table_z_m") else -np.inf
    w, h = spec.size_m
    m = spec.square_m
    sheet = np.array([[-m, -m, 0], [w + m, -m, 0], [-m, h + m, 0], [w + m, h + m, 0], [w / 2, h / 2, 0]])
    out: list[np.ndarray] = []
    tries = 0
    while len(out) < config.n_intrinsic_views:
        tries += 1
        if tries > 200 * config.n_intrinsic_views:
            raise CalibrationError("simulated rig: no room to hold the board in front of the camera")
        cTb = random_views(spec, 1, rng, distance_m=config.view_distance_m)[0]
        corners_c = sheet @ cTb[:3, :3].T + cTb[:3, 3]
        corners_w = corners_c @ wTc[:3, :3].T + wTc[:3, 3]
        corners_b = (corners_w - world_T_base[:3, 3]) @ world_T_base[:3, :3]
        d_axis = np.linalg.norm(corners_b[:, :2] - cam_in_base[:2], axis=1)
        if corners_w[:, 2].min() < table_z + 0.01 or d_axis.max() > robot_dist - 0.03:
            continue
        out.append(cTb)
    return out


def calibrate_simulated_rig(world_config: Any, out_path: str | Path | None = None,
                            config: SimCalibrationConfig = SimCalibrationConfig(),
                            host_clock=None, renderer: BoardRenderer | None = None) -> Calibration:
    """Calibrate intrinsics, extrinsics and depth of the simulated rig from rendered views.

    world_config: a sim.world.WorldConfig (anything with `.camera`, a SimCamera, and optionally
    `.world_T_base`, `.robot`) or a bare SimCamera. Writes `out_path` when given.
    """
    camera, world_T_base, robot = _parts(world_config)
    spec = config.board
    if renderer is not None:
        rend = renderer
    elif robot is not None and config.through_driver:
        rend = DriverBoardRenderer(world_config, spec, host_clock)
    elif robot is not None:
        rend = WorldBoardRenderer(world_config, spec, host_clock)
    else:
        rend = BoardRenderer(camera, spec, seed=config.seed)
    try:
        cal = _calibrate(rend, camera, world_T_base, robot, config, host_clock)
    finally:
        if hasattr(rend, "close"):
            rend.close()
    if out_path is not None:
        save_calibration(cal, out_path)
    return cal


def calibration_errors(cal: Calibration, world_config: Any) -> dict:
    """Calibrated figures against the simulator's truth (the benchmark and tests use this)."""
    camera, world_T_base, _ = _parts(world_config)
    intr: IntrinsicsCal = cal.require("intrinsics")
    out: dict[str, float] = {}
    rel = [abs(intr.fx / camera.fx - 1), abs(intr.fy / camera.fy - 1),
           abs(intr.cx - camera.cx) / camera.fx, abs(intr.cy - camera.cy) / camera.fy]
    out["intrinsics_error_rel"] = float(max(rel))
    out["focal_error_rel"] = float(max(rel[:2]))
    out["principal_point_error_px"] = float(np.hypot(intr.cx - camera.cx, intr.cy - camera.cy))
    true_bTc = invert_transform(world_T_base) @ np.asarray(camera.world_T_camera, float)
    dt, dr = pose_difference(cal.require("extrinsics").matrix(), true_bTc)
    out["extrinsic_trans_mm"] = dt * 1e3
    out["extrinsic_rot_deg"] = dr
    d = cal.require("depth")
    out["depth_bias_error_mm"] = abs(d.depth_bias_m - float(camera.depth_bias_m)) * 1e3
    out["depth_bias_err_est_mm"] = (d.depth_bias_err_m or float("nan")) * 1e3
    out["reproj_rms_px"] = float(intr.rms_px)
    out["camera_distance_m"] = float(np.linalg.norm(true_bTc[:3, 3]))
    return out


def _calibrate(rend: Any, camera: Any, world_T_base: np.ndarray, robot: Any,
               config: SimCalibrationConfig, host_clock) -> Calibration:
    spec = config.board
    rng = np.random.default_rng(config.seed)
    detector = spec.detector()
    wTc = np.asarray(camera.world_T_camera, float)
    size = (int(camera.width), int(camera.height))

    # 1. intrinsics: the board waved in front of the camera
    views: list[View] = []
    depth_views: list[tuple[np.ndarray, int]] = []
    poses = _held_views(spec, config, rng, camera, world_T_base, rend)
    for i, cTb in enumerate(progress_bar(poses, desc="board views", unit="view", enabled=config.progress)):
        rgb, depth = rend.render(wTc @ cTb)
        det = detector.detect(rgb)
        if det is not None:
            views.append(View(f"view{i}", det))
            depth_views.append((depth, len(views) - 1))
    intr = calibrate_views(views, size, spec.kind, config.intrinsics)

    # 2. extrinsics: the board on its fixture at a known pose relative to the base
    base_T_board = (mount_pose(spec, camera_side_deg(camera, world_T_base))
                    if config.base_T_board is None else np.asarray(config.base_T_board, float))
    world_T_board = world_T_base @ base_T_board
    mount_dets, mount_depths = [], []
    for _ in range(config.n_mount_frames):
        rgb, depth = rend.render(world_T_board)
        det = detector.detect(rgb)
        if det is not None:
            mount_dets.append(det)
            mount_depths.append(depth)
    if not mount_dets:
        raise CalibrationError("simulated rig: the mounted board is not visible to the camera")
    extr = extrinsics_from_board(mount_dets, intr, base_T_board, config.extrinsics)
    pose = board_pose(mount_dets, intr, config.extrinsics)

    # 3. depth: bias against the mounted board's plane (and the waved views' for the scale)
    # the depth unit the device reports (through the driver: what it set on the device)
    depth_scale = float(rend.depth_scale() if hasattr(rend, "depth_scale") else camera.depth_unit_m)
    pairs = [(d, pose.camera_T_board, det.image_points) for d, det in zip(mount_depths, mount_dets)]
    scale_pairs = []
    for depth, vi in depth_views:
        try:
            p = board_pose(views[vi].detection, intr, config.extrinsics)
        except CalibrationError:
            continue
        if p.ambiguity_ratio >= config.extrinsics.min_ambiguity_ratio:
            scale_pairs.append((depth, p.camera_T_board, views[vi].detection.image_points))
    centre = np.array([spec.size_m[0] / 2, spec.size_m[1] / 2, 0.0])
    z_centre = float((pose.camera_T_board[:3, :3] @ centre + pose.camera_T_board[:3, 3])[2])
    f_rel = (intr.std_fx_fy_cx_cy[0] / intr.fx) if intr.std_fx_fy_cx_cy else 0.0
    pose_std = float(np.hypot(pose.point_depth_std(centre), z_centre * f_rel))
    depth_cal, depth_fig = calibrate_depth(pairs, depth_scale, spec, intr, config.depth, pose_std,
                                           scale_views=scale_pairs)

    errors = {"reproj_rms_px": intr.rms_px, "intrinsics_std_fx_px": intr.std_fx_fy_cx_cy[0],
              "extrinsic_residual_px": extr.residual_px, "board_ambiguity_ratio": extr.ambiguity_ratio,
              **depth_fig}
    sections: dict[str, Any] = {"intrinsics": intr, "extrinsics": extr, "depth": depth_cal}
    if robot is not None:
        # 4. marker colours: a few frames of the straight robot, no board
        frames = [rend.render(None)[0] for _ in range(config.n_marker_frames)]
        sections["markers"] = fit_marker_colours(
            frames, intr, extr.camera_T_base(), robot.marker_s, robot.marker_radius, config.markers)
        errors.update({f"marker_{k}": v for k, v in sections["markers"].separation.items()})
    if robot is not None and config.controller and isinstance(rend, WorldBoardRenderer):
        # 5. encoders and MCU clock through the serial driver on the fake controller
        from calibration.sim_controller import calibrate_simulated_controller

        enc, clk, figs = calibrate_simulated_controller(rend.world, rend.world.clock,
                                                        config.fake_controller)
        sections["encoders"], sections["clock"] = enc, clk
        errors.update({k: v for k, v in figs.items() if not k.startswith("_")})
    cal = new_calibration(config.rig_id, host_clock=host_clock, errors=errors,
                          notes={"procedure": "calibration.sim.calibrate_simulated_rig",
                                 "board": spec.__dict__, "seed": config.seed,
                                 "base_T_board": base_T_board.tolist()}, **sections)
    return cal

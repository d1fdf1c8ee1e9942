"""A small ray-cast RGB-D scene with known answers, for the labeller's tests and as the benchmark's
fallback while no simulated-rig recording is at hand.

Independent of `sim/` on purpose: it pins down the exact geometry (sphere markers on a
constant-curvature backbone, spacer disks, a loading wire, D435-like depth noise and edge holes),
so the labeller's accuracy is checked against centres it never sees.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np

from labeling.camera import CameraModel
from tdcr.transforms import transform


@dataclass(frozen=True)
class HsvBox:
    """The calibration's HSV-box colour model semantics (OpenCV float HSV, hue in degrees)."""

    hue_center_deg: float = 5.0
    hue_halfwidth_deg: float = 20.0
    sat_min: float = 0.5
    sat_max: float = 1.0
    val_min: float = 0.12
    val_max: float = 1.0

    def mask(self, rgb: np.ndarray) -> np.ndarray:
        hsv = cv2.cvtColor(np.asarray(rgb).astype(np.float32) / 255.0, cv2.COLOR_RGB2HSV)
        h, s, v = hsv[..., 0], hsv[..., 1], hsv[..., 2]
        dh = np.abs((h - self.hue_center_deg + 180.0) % 360.0 - 180.0)
        return ((dh <= self.hue_halfwidth_deg) & (s >= self.sat_min) & (s <= self.sat_max)
                & (v >= self.val_min) & (v <= self.val_max))


def default_base_T_camera(distance_m: float = 0.35, height_m: float = 0.055) -> np.ndarray:
    """Camera looking horizontally at the robot along +y of robot_base, image up = +z."""
    T = np.eye(4)
    T[:3, :3] = np.array([[1.0, 0, 0], [0, 0, 1.0], [0, -1.0, 0]])
    T[:3, 3] = [0.0, -distance_m, height_m]
    return T


def default_camera(distortion: bool = True) -> CameraModel:
    K = np.array([[615.0, 0, 321.5], [0, 614.0, 238.7], [0, 0, 1]])
    dist = np.array([0.06, -0.12, 0.0008, -0.0005, 0.03]) if distortion else np.zeros(5)
    return CameraModel(640, 480, K, dist)


@dataclass
class Robot:
    length: float = 0.100
    marker_s: tuple[float, ...] = (0.02, 0.04, 0.06, 0.08, 0.10)
    marker_radius: float = 0.004
    disk_s: tuple[float, ...] = (0.0, 0.03, 0.05, 0.07, 0.09)
    disk_radius: float = 0.009
    rod_radius: float = 0.0012

    def to_dict(self) -> dict:
        return {"length": self.length, "marker_s": list(self.marker_s),
                "marker_radius": self.marker_radius, "disk_radius": self.disk_radius}


def arc(s: np.ndarray, theta_tip: float, phi: float, length: float) -> tuple[np.ndarray, np.ndarray]:
    """Points and tangents of a constant-curvature backbone in robot_base."""
    s = np.asarray(s, dtype=float)
    k = theta_tip / length
    if abs(k) < 1e-9:
        r_, z = np.zeros_like(s), s
        tr, tz = np.zeros_like(s), np.ones_like(s)
    else:
        r_, z = (1 - np.cos(k * s)) / k, np.sin(k * s) / k
        tr, tz = np.sin(k * s), np.cos(k * s)
    c, sn = np.cos(phi), np.sin(phi)
    p = np.stack([r_ * c, r_ * sn, z], axis=1)
    t = np.stack([tr * c, tr * sn, tz], axis=1)
    return p, t


@dataclass
class Frame:
    color: np.ndarray                 # HxWx3 uint8 RGB
    depth: np.ndarray                 # HxW uint16
    markers_camera: np.ndarray        # Kx3 true sphere centres (= backbone points), camera_color
    markers_base: np.ndarray          # Kx3, robot_base
    visible_fraction: np.ndarray      # K, share of each sphere's silhouette that is seen


@dataclass
class Scene:
    camera: CameraModel = field(default_factory=default_camera)
    base_T_camera: np.ndarray = field(default_factory=default_base_T_camera)
    robot: Robot = field(default_factory=Robot)
    depth_unit_m: float = 0.0001
    depth_noise: bool = True
    holes: bool = True
    image_noise: float = 2.0
    wire: bool = True
    marker_rgb: tuple[float, float, float] = (0.85, 0.12, 0.08)
    supersample: int = 2
    pulley_base: tuple[float, float, float] = (0.12, 0.0, 0.11)

    def render(self, theta: float, phi: float, rng: np.random.Generator,
               hide: tuple[int, ...] = (), extra: tuple = ()) -> Frame:
        """One frame of the arc (tip angle theta, bending plane phi).

        hide: marker indices left out; extra: more objects in camera_color, as
        ("sphere", centre, radius, rgb, -1) or ("capsule", a, radius, rgb, b).
        """
        cam, R = self.camera, self.robot
        cam_T_base = np.linalg.inv(self.base_T_camera)
        pm, _ = arc(np.array(R.marker_s), theta, phi, R.length)
        pd, td = arc(np.array(R.disk_s), theta, phi, R.length)
        sr = np.linspace(0, R.length, 40)
        prod, _ = arc(sr, theta, phi, R.length)
        mc = transform(cam_T_base, pm)
        objs: list[tuple] = []
        for k in range(len(R.marker_s)):
            if k not in hide:
                objs.append(("sphere", mc[k], R.marker_radius, self.marker_rgb, k))
        for o in extra:
            objs.append((o[0], np.asarray(o[1], float), o[2], o[3],
                         o[4] if o[0] == "sphere" else np.asarray(o[4], float)))
        for c, n in zip(transform(cam_T_base, pd), td @ cam_T_base[:3, :3].T):
            objs.append(("disk", c, R.disk_radius, (0.82, 0.82, 0.8), n))
        rod = transform(cam_T_base, prod)
        for a, b in zip(rod[:-1], rod[1:]):
            objs.append(("capsule", a, R.rod_radius, (0.25, 0.25, 0.27), b))
        if self.wire:
            tip = mc[-1]
            pul = transform(cam_T_base, np.array([self.pulley_base]))[0]
            objs.append(("capsule", tip, 0.0004, (0.15, 0.15, 0.15), pul))
        return self._raycast(objs, mc, pm, rng)

    def _raycast(self, objs, mc, pm, rng) -> Frame:
        with np.errstate(invalid="ignore", divide="ignore"):
            return self._raycast_(objs, mc, pm, rng)

    def _raycast_(self, objs, mc, pm, rng) -> Frame:
        cam = self.camera
        H, W, ss = cam.height, cam.width, self.supersample
        offs = (np.arange(ss) + 0.5) / ss - 0.5
        gx = np.gradient(cam.rays_xy.astype(np.float64), axis=1)
        gy = np.gradient(cam.rays_xy.astype(np.float64), axis=0)
        color_acc = np.zeros((H, W, 3))
        z_center = None
        light = np.array([-0.4, -0.6, -0.7]); light /= np.linalg.norm(light)
        K = len(mc)
        seen = np.zeros(K)
        total = np.zeros(K)
        samples = [(None, 0.0, 0.0)] + [(1, ox, oy) for oy in offs for ox in offs]
        for is_colour, ox, oy in samples:
                xy = cam.rays_xy + ox * gx + oy * gy
                rays = np.concatenate([xy, np.ones((H, W, 1))], axis=2)
                rays /= np.linalg.norm(rays, axis=2, keepdims=True)
                # background: a wall 0.6 m away (range along ray)
                t_best = 0.6 / rays[..., 2]
                tex = 0.33 + 0.04 * np.sin(xy[..., 0] * 40) * np.cos(xy[..., 1] * 30)
                col = np.repeat(tex[..., None], 3, axis=2) * np.array([1.0, 0.97, 0.9])
                owner = np.full((H, W), -2)
                for o in objs:
                    kind, c, r = o[0], o[1], o[2]
                    uv = cam.project(np.array([c]))[0] if kind != "capsule" else None
                    if kind == "capsule":
                        uvab = cam.project(np.array([c, o[4]]))
                        lo = np.floor(uvab.min(0) - 6).astype(int)
                        hi = np.ceil(uvab.max(0) + 6).astype(int)
                    else:
                        rad = cam.f * r / max(c[2] - r, 1e-3) + 4
                        lo = np.floor(uv - rad).astype(int)
                        hi = np.ceil(uv + rad).astype(int)
                    x0, y0 = max(lo[0], 0), max(lo[1], 0)
                    x1, y1 = min(hi[0] + 1, W), min(hi[1] + 1, H)
                    if x0 >= x1 or y0 >= y1:
                        continue
                    u = rays[y0:y1, x0:x1]
                    if kind == "sphere":
                        b = u @ c
                        disc = b * b - (c @ c - r * r)
                        hit = disc > 0
                        t = np.where(hit, b - np.sqrt(np.maximum(disc, 0)), np.inf)
                        if o[4] >= 0 and is_colour is not None:
                            total[o[4]] += hit.sum()
                        P = u * t[..., None]
                        n = (P - c) / r
                    elif kind == "disk":
                        nrm = o[4]
                        den = u @ nrm
                        t = np.where(np.abs(den) > 1e-9, (c @ nrm) / np.where(den == 0, 1, den), np.inf)
                        P = u * t[..., None]
                        hit = (np.linalg.norm(P - c, axis=-1) <= r) & (t > 0)
                        t = np.where(hit, t, np.inf)
                        n = np.broadcast_to(nrm * -np.sign(c @ nrm), P.shape)
                    else:
                        a, bb = c, o[4]
                        d = bb - a
                        L = np.linalg.norm(d); d = d / L
                        # closest approach of ray (origin 0, dir u) and line a + s d
                        ud = u @ d
                        den = 1 - ud * ud
                        s_line = ((u @ a) * ud - (a @ d)) / np.maximum(den, 1e-9)
                        s_line = np.clip(s_line, 0, L)
                        q = a + s_line[..., None] * d
                        t_ray = np.maximum((u * q).sum(-1), 0)
                        dist = np.linalg.norm(u * t_ray[..., None] - q, axis=-1)
                        hit = dist <= r
                        t = np.where(hit, t_ray - np.sqrt(np.maximum(r * r - dist * dist, 0)), np.inf)
                        P = u * t[..., None]
                        n = P - q
                        n = n / np.maximum(np.linalg.norm(n, axis=-1, keepdims=True), 1e-12)
                    sub_t = t_best[y0:y1, x0:x1]
                    closer = t < sub_t
                    if not closer.any():
                        continue
                    shade = 0.35 + 0.65 * np.clip(-(n @ light), 0, None)
                    rgb = np.asarray(o[3]) * shade[..., None]
                    sub_t[closer] = t[closer]
                    col[y0:y1, x0:x1][closer] = rgb[closer]
                    owner[y0:y1, x0:x1][closer] = o[4] if kind == "sphere" else -3
                if is_colour is None:
                    z_center = t_best * rays[..., 2]
                    continue
                color_acc += col
                for k in range(K):
                    seen[k] += (owner == k).sum()
        color = color_acc / (ss * ss) * 255.0
        color += rng.normal(0, self.image_noise, color.shape)
        color = np.clip(np.round(color), 0, 255).astype(np.uint8)
        z = z_center
        if self.depth_noise:
            f = cam.f
            sigma = z * z * 0.08 / (f * 0.050)
            wn = rng.normal(0, 1, z.shape)
            cn = cv2.GaussianBlur(wn, (0, 0), 1.2)
            cn /= cn.std()
            z = z + sigma * cn
        if self.holes:
            gxz = np.abs(np.diff(z_center, axis=1, prepend=z_center[:, :1]))
            gyz = np.abs(np.diff(z_center, axis=0, prepend=z_center[:1, :]))
            edge = (np.maximum(gxz, gyz) > 0.005).astype(np.uint8)
            edge = cv2.dilate(edge, np.ones((3, 3), np.uint8)).astype(bool)
            z = np.where(edge & (rng.random(z.shape) < 0.5), 0.0, z)
        depth = np.clip(np.round(z / self.depth_unit_m), 0, 65535).astype(np.uint16)
        vis = np.where(total > 0, seen / np.maximum(total, 1), 0.0)
        return Frame(color, depth, mc, pm, vis)

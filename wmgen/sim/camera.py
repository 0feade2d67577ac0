"""Perspective RGB camera: flat ground, road, markings, sky and vehicles as shaded boxes.

The camera is rigid on the ego and the ground is the plane z = 0, so every
pixel's ray, and the ego-frame point where it meets the ground, never change.
``CameraRenderer`` precomputes them once. Per frame it

1. maps the ground points into a world-frame coverage raster of the road
   (``wmgen.sim.geometry.ground_raster``) and samples it with one ``cv2.remap``;
2. intersects the pixel rays of each vehicle's projected bounding rectangle
   with that vehicle's oriented box (slab test, all vehicles in one batch) and
   keeps the nearest hit per pixel (exact z-buffer); faces are shaded by the sun;
3. blends everything towards fog / horizon colour by distance and adds noise.

Every pixel is written by step 1 (sky pixels by a per-appearance background).
"""

from __future__ import annotations

import math

import cv2
import numpy as np

from wmgen.sim.appearance import Appearance
from wmgen.sim.config import CameraConfig, SensorConfig
from wmgen.sim.geometry import GroundRaster
from wmgen.sim.state import SceneState

VEHICLE_HEIGHT = 1.5  # box height of every vehicle [m]
_NEAR = 0.05  # corners closer than this to the image plane make a box span the whole image [m]
_HEADLIGHT_RANGE = 30.0  # headlight fall-off distance [m]


def project_points(camera: CameraConfig, points_ego: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Ego-frame points (N, 3) to continuous pixels (N, 2) (col, row) and depth (N,) along the axis.

    A pixel (i, j) covers [i, i+1) x [j, j+1); pixels are NaN where depth <= 0.
    """
    pts = np.asarray(points_ego, dtype=np.float64).reshape(-1, 3)
    t = camera.extrinsics()
    p_cam = (pts - t[:3, 3]) @ t[:3, :3]  # (N, 3) = R^T (p - c) row-wise
    depth = p_cam[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        uvw = p_cam @ camera.intrinsics().T  # (N, 3)
        pix = uvw[:, :2] / uvw[:, 2:3]
    pix[depth <= 0] = np.nan
    return pix, depth


def bev_cells_in_view(sensors: SensorConfig, height_m: float = 0.0) -> np.ndarray:
    """(size, size) bool over ``sensors``' BEV raster: the cells whose centre, ``height_m`` above
    the ground, projects inside the image of at least one camera (in front of it). Occlusion is
    not modelled. ``research/bev_visibility.py`` bounds a camera-only decoder's BEV with it."""
    bev = sensors.bev
    rows, cols = np.meshgrid(np.arange(bev.size) + 0.5, np.arange(bev.size) + 0.5, indexing="ij")
    # the inverse of BEVConfig.ego_to_pixel: col = size/2 - y/res, row = ego_row*size - x/res
    x = (bev.ego_row * bev.size - rows) * bev.resolution
    y = (bev.size / 2.0 - cols) * bev.resolution
    pts = np.stack([x, y, np.full_like(x, height_m)], axis=-1).reshape(-1, 3)
    seen = np.zeros(len(pts), bool)
    for cam in sensors.cameras:
        pix, depth = project_points(cam, pts)
        with np.errstate(invalid="ignore"):
            seen |= (depth > 0) & (pix[:, 0] >= 0) & (pix[:, 0] < cam.width) & (pix[:, 1] >= 0) \
                & (pix[:, 1] < cam.height)
    return seen.reshape(bev.size, bev.size)


def _smoothstep(x: np.ndarray, lo: float, hi: float) -> np.ndarray:
    u = np.clip((x - lo) / (hi - lo), 0.0, 1.0)
    return u * u * (3.0 - 2.0 * u)


def vehicle_colors(ids: np.ndarray, palette: np.ndarray) -> np.ndarray:
    """Body colour (N, 3) per vehicle id: a palette entry and a brightness, both stable per id."""
    ids = np.asarray(ids, dtype=np.int64)
    h = (ids * 2654435761) % (1 << 32)  # Knuth multiplicative hash
    pick = palette[(h >> 7) % len(palette)]  # (N, 3)
    bright = 0.85 + 0.3 * ((h >> 17) % 64) / 63.0  # (N,)
    return np.clip(pick * bright[:, None], 0, 255)


class CameraRenderer:
    """Renders one CameraConfig; everything that does not change per frame is computed here."""

    def __init__(self, camera: CameraConfig, raster_cell: float) -> None:
        self.camera = camera
        self.raster_cell = raster_cell
        h, w = camera.height, camera.width
        t = camera.extrinsics()
        self.rot, self.origin = t[:3, :3], t[:3, 3].copy()  # camera-to-ego rotation (3, 3), centre (3,)
        if self.origin[2] <= 0:
            raise ValueError(f"camera {camera.name!r}: position z must be above the ground, got {self.origin[2]}")
        k_inv = np.linalg.inv(camera.intrinsics())
        u, v = np.meshgrid(np.arange(w) + 0.5, np.arange(h) + 0.5)  # (H, W) pixel centres
        pix = np.stack([u, v, np.ones_like(u)], axis=-1).reshape(-1, 3)  # (HW, 3)
        dirs = (pix @ k_inv.T) @ self.rot.T  # (HW, 3) ego-frame ray directions
        self.dirs = dirs / np.linalg.norm(dirs, axis=1, keepdims=True)
        dz = self.dirs[:, 2]
        self.is_ground = dz < -1e-9  # (HW,)
        with np.errstate(divide="ignore"):
            dist = np.where(self.is_ground, -self.origin[2] / np.where(self.is_ground, dz, -1.0), np.inf)
        self.ground_dist = dist  # (HW,) ray length to the ground [m], inf for sky
        # ground point per pixel, clamped to a far radius (beyond it everything is horizon colour)
        self.far = min(camera.max_distance, 12000.0 * raster_cell)
        flat = self.dirs[:, :2] / np.maximum(np.linalg.norm(self.dirs[:, :2], axis=1, keepdims=True), 1e-9)
        reach = np.minimum(np.where(self.is_ground, dist * np.linalg.norm(self.dirs[:, :2], axis=1), np.inf), self.far)
        self.ground_xy = self.origin[:2] + flat * reach[:, None]  # (HW, 2) ego frame
        self._looks: dict[str, tuple[np.ndarray, np.ndarray, np.ndarray]] = {}

    # ------------------------------------------------------------------ per appearance

    def _haze(self, app: Appearance, dist: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Weights (N, 1) kept of the surface colour, and the additive colour (N, 3), at ray lengths dist."""
        horizon = self._horizon(app)
        fog = 1.0 - np.exp(-app.fog_density * np.minimum(dist, 1e6))  # (N,)
        fade = _smoothstep(dist, 0.6 * self.far, self.far)  # (N,) to horizon at max_distance
        keep = (1.0 - fog) * (1.0 - fade)
        add = (fog * (1.0 - fade))[:, None] * np.asarray(app.fog_color) + fade[:, None] * horizon
        return keep[:, None], add

    def _horizon(self, app: Appearance) -> np.ndarray:
        w = 1.0 - math.exp(-app.fog_density * self.far)
        return (1 - w) * np.asarray(app.sky_horizon) + w * np.asarray(app.fog_color)

    def _look(self, app: Appearance) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(M (HW, 1), B (HW, 3), palette): image = ground colour * M + B before vehicles."""
        cached = self._looks.get(app.name)
        if cached is not None and cached[3] is app:
            return cached[:3]
        sun_z = max(0.0, app.sun_direction[2])
        light = app.ambient + app.diffuse * sun_z + self._headlight(app, self.ground_dist, self.ground_xy)
        keep, add = self._haze(app, np.where(self.is_ground, self.ground_dist, self.far))
        m = np.where(self.is_ground[:, None], light[:, None] * keep, 0.0)
        # sky: horizon colour up to the zenith colour with elevation
        elev = np.clip(self.dirs[:, 2], 0.0, 1.0)
        w = np.sqrt(np.clip(elev / 0.6, 0.0, 1.0))[:, None]
        w_fog = 1.0 - math.exp(-app.fog_density * self.far)
        zenith = (1 - w_fog) * np.asarray(app.sky_zenith) + w_fog * np.asarray(app.fog_color)
        sky = (1 - w) * self._horizon(app) + w * zenith  # (HW, 3)
        b = np.where(self.is_ground[:, None], add, sky)
        palette = np.asarray(app.vehicle_colors, dtype=np.float64)
        entry = (m.astype(np.float32), b.astype(np.float32), palette)
        self._looks[app.name] = (*entry, app)
        return entry

    @staticmethod
    def _headlight(app: Appearance, dist: np.ndarray, xy: np.ndarray) -> np.ndarray:
        if app.headlight <= 0:
            return np.zeros(len(dist))
        cone = _smoothstep(xy[:, 0] - 1.5 * np.abs(xy[:, 1]), -3.0, 6.0)  # lit ahead, dark to the sides
        return app.headlight * np.exp(-np.minimum(dist, 1e6) / _HEADLIGHT_RANGE) * cone

    # ------------------------------------------------------------------ per frame

    def _ground(self, scene: SceneState, raster: GroundRaster) -> np.ndarray:
        """Road and marking coverage (HW, 2) float32 in 0..1 under every pixel's ground point."""
        h, w = self.camera.height, self.camera.width
        x, y, yaw = (float(v) for v in scene.ego_pose)
        c, s = math.cos(yaw), math.sin(yaw)
        a = np.array([[c, s], [-s, c]]) / raster.cell  # ego xy row-vector -> raster units
        rc = self.ground_xy @ a + ((np.array([x, y]) - raster.origin) / raster.cell - 0.5)  # (HW, 2)
        lo = np.maximum(np.floor(rc.min(axis=0)).astype(int) - 1, 0)
        hi = np.minimum(np.ceil(rc.max(axis=0)).astype(int) + 2, raster.image.shape[1::-1])
        if np.any(hi <= lo):
            return np.zeros((h * w, 2), np.float32)
        window = raster.image[lo[1] : hi[1], lo[0] : hi[0]]  # view, no copy
        maps = (rc - lo).astype(np.float32).reshape(h, w, 2)
        cov = cv2.remap(window, maps, None, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
        return cov.reshape(h * w, 2).astype(np.float32) * (1.0 / 255.0)

    def _vehicle_hits(self, scene: SceneState) -> tuple[np.ndarray, ...] | None:
        """Nearest box hit per covered pixel: (pix (K,), dist (K,), vehicle (K,), normal_ego (K, 3))."""
        veh = np.asarray(scene.vehicles, dtype=np.float64).reshape(-1, 5)
        if len(veh) == 0:
            return None
        cam = self.camera
        ctr = scene.world_to_ego(veh[:, :2])  # (N, 2)
        reach = np.hypot(ctr[:, 0] - self.origin[0], ctr[:, 1] - self.origin[1])
        keep = np.flatnonzero(reach < self.far + veh[:, 3])
        if len(keep) == 0:
            return None
        ctr, veh = ctr[keep], veh[keep]
        psi = veh[:, 2] - float(scene.ego_pose[2])  # (V,) yaw in the ego frame
        cp, sp = np.cos(psi), np.sin(psi)
        half = np.stack([veh[:, 3] / 2, veh[:, 4] / 2, np.full(len(veh), VEHICLE_HEIGHT / 2)], axis=1)  # (V, 3)
        # 1. projected bounding rectangle of the 8 corners
        sx = np.array([-1, 1, 1, -1, -1, 1, 1, -1.0])
        sy = np.array([-1, -1, 1, 1, -1, -1, 1, 1.0])
        lx, ly = sx * half[:, :1], sy * half[:, 1:2]  # (V, 8) box-local corners
        corners = np.stack(
            [ctr[:, :1] + cp[:, None] * lx - sp[:, None] * ly,
             ctr[:, 1:] + sp[:, None] * lx + cp[:, None] * ly,
             np.repeat([[0, 0, 0, 0, 1, 1, 1, 1.0]], len(veh), axis=0) * VEHICLE_HEIGHT],
            axis=-1,
        )  # (V, 8, 3) ego frame
        p_cam = (corners - self.origin) @ self.rot  # (V, 8, 3)
        z = p_cam[..., 2]
        vis = np.flatnonzero(z.max(axis=1) > _NEAR)
        if len(vis) == 0:
            return None
        k = cam.intrinsics()
        zc = np.maximum(z[vis], _NEAR)
        u = k[0, 0] * p_cam[vis, :, 0] / zc + k[0, 2]  # (V', 8)
        v = k[1, 1] * p_cam[vis, :, 1] / zc + k[1, 2]
        straddle = z[vis].min(axis=1) <= _NEAR  # a corner behind the image plane: search the whole image
        big = float(max(cam.width, cam.height) * 4)
        c0 = np.where(straddle, 0, np.floor(np.clip(u.min(1), -big, big) - 0.5)).clip(0, cam.width - 1)
        c1 = np.where(straddle, cam.width - 1, np.ceil(np.clip(u.max(1), -big, big) - 0.5)).clip(-1, cam.width - 1)
        r0 = np.where(straddle, 0, np.floor(np.clip(v.min(1), -big, big) - 0.5)).clip(0, cam.height - 1)
        r1 = np.where(straddle, cam.height - 1, np.ceil(np.clip(v.max(1), -big, big) - 0.5)).clip(-1, cam.height - 1)
        rw = np.maximum(c1 - c0 + 1, 0).astype(np.int64)  # (V',)
        rh = np.maximum(r1 - r0 + 1, 0).astype(np.int64)
        n = rw * rh
        if n.sum() == 0:
            return None
        # 2. one (pixel, vehicle) pair per pixel of each rectangle
        vid = np.repeat(vis, n)  # (T,) index into the kept vehicles
        rect = np.repeat(np.arange(len(vis)), n)
        local = np.arange(n.sum()) - np.repeat(np.cumsum(n) - n, n)
        col = c0.astype(np.int64)[rect] + local % rw[rect]
        row = r0.astype(np.int64)[rect] + local // rw[rect]
        pix = row * cam.width + col  # (T,)
        # 3. slab test in each box's frame
        d = self.dirs[pix]  # (T, 3)
        rel = self.origin - np.concatenate([ctr, half[:, 2:]], axis=1)  # (V, 3) camera minus box centre
        ox = cp * rel[:, 0] + sp * rel[:, 1]
        oy = -sp * rel[:, 0] + cp * rel[:, 1]
        o_l = np.stack([ox, oy, rel[:, 2]], axis=1)[vid]  # (T, 3)
        c, s = cp[vid], sp[vid]
        d_l = np.stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1], d[:, 2]], axis=1)  # (T, 3)
        d_l = np.where(np.abs(d_l) < 1e-12, 1e-12, d_l)
        inv = 1.0 / d_l
        hv = half[vid]
        t1, t2 = (-hv - o_l) * inv, (hv - o_l) * inv  # (T, 3)
        t_in, t_out = np.minimum(t1, t2), np.maximum(t1, t2)
        t_near, t_far = t_in.max(axis=1), t_out.min(axis=1)
        hit = np.flatnonzero((t_near <= t_far) & (t_near > 0))
        if len(hit) == 0:
            return None
        pix, t_near, vid, axis = pix[hit], t_near[hit], vid[hit], t_in[hit].argmax(axis=1)
        # 4. z-buffer: the nearest hit per pixel wins
        depth = np.full(cam.width * cam.height, np.inf)
        np.minimum.at(depth, pix, t_near)
        win = np.flatnonzero(t_near <= depth[pix])
        pix, t_near, vid, axis = pix[win], t_near[win], vid[win], axis[win]
        sign = -np.sign(d_l[hit[win], axis])  # the face normal points back at the camera
        c, s = cp[vid], sp[vid]
        normal = np.zeros((len(pix), 3))
        normal[:, 0] = np.where(axis == 0, c, np.where(axis == 1, -s, 0.0)) * sign
        normal[:, 1] = np.where(axis == 0, s, np.where(axis == 1, c, 0.0)) * sign
        normal[:, 2] = np.where(axis == 2, sign, 0.0)
        return pix, t_near, keep[vid], normal

    def render(self, scene: SceneState, raster: GroundRaster, app: Appearance, rng: np.random.Generator) -> np.ndarray:
        """The camera image (H, W, 3) uint8 RGB of ``scene`` under ``app``."""
        h, w = self.camera.height, self.camera.width
        m, b, palette = self._look(app)
        cov = self._ground(scene, raster)  # (HW, 2)
        off, asphalt, mark = (np.asarray(cc, dtype=np.float32) for cc in (app.ground, app.asphalt, app.marking))
        col = off + cov[:, :1] * (asphalt - off)  # (HW, 3)
        col += cov[:, 1:] * (mark - col)
        img = col * m + b  # (HW, 3) float32
        hits = self._vehicle_hits(scene)
        if hits is not None:
            pix, dist, vid, normal = hits
            yaw = float(scene.ego_pose[2])
            sx, sy, sz = app.sun_direction
            sun = np.array([math.cos(yaw) * sx + math.sin(yaw) * sy, -math.sin(yaw) * sx + math.cos(yaw) * sy, sz])
            light = app.ambient + app.diffuse * np.maximum(normal @ sun, 0.0)  # (K,)
            if app.headlight > 0:
                light = light + app.headlight * np.exp(-dist / _HEADLIGHT_RANGE)
            body = vehicle_colors(np.asarray(scene.vehicle_ids)[vid], palette)  # (K, 3)
            keep, add = self._haze(app, dist)
            img[pix] = body * (light[:, None] * keep) + add
        img = img.reshape(h, w, 3)
        if app.noise_sigma > 0:
            img += rng.standard_normal((h, w, 3), dtype=np.float32) * np.float32(app.noise_sigma)
        return np.clip(img, 0, 255).astype(np.uint8)

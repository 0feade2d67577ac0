"""Geometry of the scene-grid state: an ego-centred, ego-aligned grid of cells on the ground.

The grid uses the BEV raster's orientation (``wmgen.sim.config.BEVConfig``): row 0 is the
farthest ahead, column 0 the farthest left; a cell's centre in the ego frame (x forward,
y left) is ``x = ahead_m − (row + ½)·cell_m``, ``y = side_m − (col + ½)·cell_m``.

Everything here is parameter-free and differentiable where it matters:

* ``warp`` resamples a grid into a new ego frame given the new pose in the old frame, so the
  history follows the ego (bilinear, zeros where the old grid did not reach); its gradient
  reaches the motion, and through ``bicycle`` the action that produced it;
* ``bicycle`` is highway-env's kinematic bicycle (the simulator's ``Vehicle.step``) in torch;
* ``lift_points`` projects each cell's points at a few heights into every camera (pinhole K,
  camera-to-ego T_E_C): where the encoder samples image features, with no learned depth;
* ``ground_points`` is the lift in reverse: each camera pixel's ray meets the ground at a point
  that the camera decoders look the grid up at;
* ``range_raster`` marks a range scan's hits and the free space before them in the cells.

Shapes: a grid (N, C, Gh, Gw); ego points (..., 2) [m]; motion (N, 3) = dx, dy [m], dyaw
[rad] of the new ego pose in the old ego frame (``ego_motion[..., [0, 1, 5]]`` of a dataset).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F

DT = 0.1  # s, the simulator's step (10 Hz)
WHEELBASE_M = 5.0  # highway-env's vehicle length: the bicycle's wheelbase
MAX_STEERING_RAD = math.pi / 4  # steering action 1 = 45° front-wheel angle
ACCELERATION_RANGE = 5.0  # acceleration action 1 = 5 m/s²
MAX_SPEED = 40.0  # m/s, highway-env's Vehicle.MAX_SPEED
RATE_PLANE_UNIT = 10.0  # m/s per unit of ``range_raster``'s range-rate plane


@dataclass(frozen=True)
class GridConfig:
    """Extent, resolution and widths of the scene grid (``WorldModelConfig.latent = "bev"``)."""

    cell_m: float = 2.0
    ahead_m: float = 80.0  # the highway expert brakes for a leader ~50-65 m ahead
    behind_m: float = 16.0
    side_m: float = 16.0  # half the width
    state_channels: int = 8  # s_t per cell
    history_channels: int = 32  # H_t per cell
    hidden_channels: int = 32  # width of the posterior, prior and lift convolutions
    feature_channels: int = 32  # image features lifted into each cell
    heights: tuple[float, ...] = (0.5, 1.0, 1.5)  # m above the ground where each cell samples the cameras
    policy_channels: int = 16  # width of the policy's strided convolutions
    # the policy also reads the route raster (full BEV resolution): lane-keeping needs the ego's
    # offset from the route to well under a cell; imagination moves the raster with the ego
    policy_route: bool = False
    # the posterior reads the ego's previous action, speed and ego-motion (the paper's inputs). Off,
    # they stay out of s_t: the policy then cannot read the expert's previous action back from its
    # state and copy it (open loop the copy carried most of the acceleration fit, closed loop it is
    # a copy of its own action and it never brakes); the prior still reads them, the policy the speed
    posterior_ego: bool = True
    # a head decodes the range scan's planes (return, free space, range rate) in every cell from
    # s_t, a likelihood term of the ELBO (``loss.scan_weight``): the camera and BEV targets ask the
    # state for nothing beyond the BEV's reach and for no velocities; this asks for the cars out to
    # the grid's edge and for how fast each closes. Needs the range scan (``range_beams`` > 0)
    scan_head: bool = False
    # the policy also reads the nearest return ahead in its own lane's corridor and in the two beside
    # it (distance, range rate, how sure), from the scan head's planes of s_t (``lead_readout``): what
    # the expert's car-following and lane changes follow, in a form the policy need not find itself
    # among the flattened cells. Needs ``scan_head``; posterior and imagined states alike
    policy_lead: bool = False

    def __post_init__(self) -> None:
        if self.cell_m <= 0:
            raise ValueError(f"grid.cell_m must be > 0, got {self.cell_m}")
        for name in ("ahead_m", "behind_m", "side_m"):
            v = getattr(self, name)
            if v < 0 or abs(v / self.cell_m - round(v / self.cell_m)) > 1e-6:
                raise ValueError(f"grid.{name} ({v}) must be >= 0 and a multiple of grid.cell_m ({self.cell_m})")
        if self.rows < 4 or self.cols < 4:
            raise ValueError(f"the grid must be at least 4 x 4 cells, got {self.rows} x {self.cols}: "
                             "raise grid.ahead_m/behind_m/side_m or lower grid.cell_m")
        if self.policy_lead and not self.scan_head:
            raise ValueError("grid.policy_lead reads the scan head's planes: set grid.scan_head=true as well")
        if not self.heights:
            raise ValueError("grid.heights: at least one sampling height is required")
        object.__setattr__(self, "heights", tuple(float(h) for h in self.heights))

    @property
    def rows(self) -> int:
        return round((self.ahead_m + self.behind_m) / self.cell_m)

    @property
    def cols(self) -> int:
        return round(2 * self.side_m / self.cell_m)

    @property
    def cells(self) -> int:
        return self.rows * self.cols


def raster_grid(size: int, resolution: float, ego_row: float) -> GridConfig:
    """The BEV raster's geometry (``BEVConfig``: size px, m/px, the ego's row as a fraction) as a
    grid of one cell per pixel, so that ``GridGeometry.warp`` moves a raster with the ego."""
    ahead = ego_row * size * resolution
    return GridConfig(cell_m=resolution, ahead_m=ahead, behind_m=size * resolution - ahead,
                      side_m=size * resolution / 2.0)


class GridGeometry:
    """The grid's cell centres and the maps between the ego frame and grid coordinates."""

    def __init__(self, cfg: GridConfig) -> None:
        self.cfg = cfg
        rows = cfg.ahead_m - (torch.arange(cfg.rows, dtype=torch.float32) + 0.5) * cfg.cell_m
        cols = cfg.side_m - (torch.arange(cfg.cols, dtype=torch.float32) + 0.5) * cfg.cell_m
        x, y = torch.meshgrid(rows, cols, indexing="ij")
        self.centres = torch.stack([x, y], dim=-1)  # (Gh, Gw, 2)
        self._beam_cache: dict = {}

    def normalise(self, xy: torch.Tensor) -> torch.Tensor:
        """Ego points (..., 2) → ``grid_sample`` coordinates (..., 2) = (u across, v down) in
        [−1, 1] at the grid's outer edges (align_corners=False)."""
        c = self.cfg
        u = 2.0 * (c.side_m - xy[..., 1]) / (2.0 * c.side_m) - 1.0
        v = 2.0 * (c.ahead_m - xy[..., 0]) / (c.ahead_m + c.behind_m) - 1.0
        return torch.stack([u, v], dim=-1)

    def sample(self, grid: torch.Tensor, xy: torch.Tensor) -> torch.Tensor:
        """grid (N, C, Gh, Gw) read bilinearly at ego points xy (N, H, W, 2) → (N, C, H, W);
        zero outside the grid."""
        return F.grid_sample(grid, self.normalise(xy).to(grid.dtype), mode="bilinear",
                             padding_mode="zeros", align_corners=False)

    def warp(self, grid: torch.Tensor, motion: torch.Tensor) -> torch.Tensor:
        """``grid`` (N, C, Gh, Gw) in the old ego frame, resampled into the new one whose pose in
        the old frame is ``motion`` (N, 3) = dx, dy, dyaw: a cell at p (new frame) reads the old
        grid at R(dyaw)·p + (dx, dy)."""
        p = self.centres.to(grid)  # (Gh, Gw, 2)
        c, s = torch.cos(motion[:, 2]), torch.sin(motion[:, 2])  # (N,)
        x = c[:, None, None] * p[..., 0] - s[:, None, None] * p[..., 1] + motion[:, 0, None, None]
        y = s[:, None, None] * p[..., 0] + c[:, None, None] * p[..., 1] + motion[:, 1, None, None]
        return self.sample(grid, torch.stack([x, y], dim=-1))

    # ------------------------------------------------------------------ sensors into the grid

    def lift_points(self, intrinsics: torch.Tensor, extrinsics: torch.Tensor, height: int, width: int
                    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Image coordinates of each cell's points at ``heights`` in each camera.

        intrinsics (N, NCAM, 3, 3), extrinsics (N, NCAM, 4, 4) camera-to-ego →
        (uv (N, NCAM, K·Gh, Gw, 2) in ``grid_sample`` coordinates of the image,
        valid (N, NCAM, K·Gh, Gw): in front of the camera and inside the image)."""
        heights = torch.tensor(self.cfg.heights, dtype=intrinsics.dtype, device=intrinsics.device)
        p = self.centres.to(intrinsics)  # (Gh, Gw, 2)
        k = len(self.cfg.heights)
        pts = torch.cat([p[None].expand(k, -1, -1, -1),
                         heights[:, None, None, None].expand(-1, *p.shape[:2], 1)], dim=-1)  # (K, Gh, Gw, 3)
        pts = pts.reshape(-1, 3)  # (P, 3)
        cam_from_ego = torch.linalg.inv(extrinsics)  # (N, NCAM, 4, 4)
        pc = pts @ cam_from_ego[..., :3, :3].transpose(-1, -2) + cam_from_ego[..., None, :3, 3]  # (N, NCAM, P, 3)
        depth = pc[..., 2]
        pix = pc @ intrinsics.transpose(-1, -2)  # (N, NCAM, P, 3)
        uv = pix[..., :2] / depth.clamp_min(1e-3)[..., None]
        valid = (depth > 0.1) & (uv[..., 0] >= 0) & (uv[..., 0] <= width) & (uv[..., 1] >= 0) & (uv[..., 1] <= height)
        norm = torch.stack([2.0 * uv[..., 0] / width - 1.0, 2.0 * uv[..., 1] / height - 1.0], dim=-1)
        norm = torch.where(valid[..., None], norm, torch.full_like(norm, -2.0))  # off-image: zeros
        shape = (*norm.shape[:2], k * self.cfg.rows, self.cfg.cols)
        return norm.reshape(*shape, 2), valid.reshape(shape)

    def ground_points(self, intrinsics: torch.Tensor, extrinsics: torch.Tensor, height: int, width: int
                      ) -> tuple[torch.Tensor, torch.Tensor]:
        """Where each pixel's ray meets the ground (the lift in reverse).

        intrinsics (NCAM, 3, 3), extrinsics (NCAM, 4, 4) → (xy (NCAM, H, W, 2) ego points [m],
        ground (NCAM, H, W) bool: the ray points down and meets the ground inside the grid)."""
        v, u = torch.meshgrid(torch.arange(height, dtype=intrinsics.dtype) + 0.5,
                              torch.arange(width, dtype=intrinsics.dtype) + 0.5, indexing="ij")
        pix = torch.stack([u, v, torch.ones_like(u)], dim=-1)  # (H, W, 3)
        rays = pix @ torch.linalg.inv(intrinsics).transpose(-1, -2)[:, None]  # (NCAM, H, W, 3) camera frame
        rays = rays @ extrinsics[:, None, :3, :3].transpose(-1, -2)  # ego frame
        origin = extrinsics[:, None, None, :3, 3]  # (NCAM, 1, 1, 3)
        down = rays[..., 2] < -1e-6
        lam = (-origin[..., 2] / rays[..., 2].clamp(max=-1e-6)).clamp(max=1e4)
        xy = origin[..., :2] + lam[..., None] * rays[..., :2]
        c = self.cfg
        inside = (xy[..., 0] <= c.ahead_m) & (xy[..., 0] >= -c.behind_m) & (xy[..., 1].abs() <= c.side_m)
        return xy, down & inside

    def range_raster(self, ranges: torch.Tensor, rates: torch.Tensor, max_range: float) -> torch.Tensor:
        """A 360° range scan in the grid: ranges, rates (N, R) [m, m/s], beam i at bearing 2π·i/R
        counter-clockwise from ego-forward → (N, 3, Gh, Gw): a return in the cell, the cell lies
        before a beam's return (free space), the mean range rate of its returns / 10 m/s."""
        n, r = ranges.shape
        c = self.cfg
        g = c.cells
        bearings = torch.arange(r, dtype=ranges.dtype, device=ranges.device) * (2 * math.pi / r)
        hit = ranges < max_range - 1e-3  # (N, R)
        hx, hy = ranges * torch.cos(bearings), ranges * torch.sin(bearings)
        row = torch.floor((c.ahead_m - hx) / c.cell_m).long()
        col = torch.floor((c.side_m - hy) / c.cell_m).long()
        inside = hit & (row >= 0) & (row < c.rows) & (col >= 0) & (col < c.cols)
        index = (torch.arange(n, device=ranges.device)[:, None] * g + row * c.cols + col).clamp(0, n * g - 1)
        w = inside.to(ranges.dtype)
        count = torch.zeros(n * g, dtype=ranges.dtype, device=ranges.device).index_add_(0, index.flatten(), w.flatten())
        rate = torch.zeros_like(count).index_add_(0, index.flatten(), (w * rates).flatten())
        count, rate = count.view(n, c.rows, c.cols), rate.view(n, c.rows, c.cols)
        # free space: the cell's centre is nearer than the return of the beam through it
        dist, beam = self._cell_beams(r, ranges.dtype, ranges.device)
        free = (dist[None] < ranges[:, beam] - 0.5 * c.cell_m).to(ranges.dtype)  # (N, Gh, Gw)
        return torch.stack([count.clamp(max=1.0), free, rate / count.clamp_min(1.0) / RATE_PLANE_UNIT], dim=1)

    def scan_planes(self, ranges: torch.Tensor, rates: torch.Tensor, max_range: float) -> torch.Tensor:
        """``range_raster`` with the rate plane in m/s (the scan head's decoded units)."""
        planes = self.range_raster(ranges, rates, max_range)
        planes[:, 2] *= RATE_PLANE_UNIT
        return planes

    def _cell_beams(self, beams: int, dtype, device) -> tuple[torch.Tensor, torch.Tensor]:
        """Each cell centre's distance from the ego (Gh, Gw) and the beam through it (Gh, Gw), kept
        per scan layout: they depend on the grid alone, and deployment rasterises every frame."""
        key = (beams, dtype, device)
        if key not in self._beam_cache:
            p = self.centres.to(dtype=dtype, device=device)
            angle = torch.atan2(p[..., 1], p[..., 0]) % (2 * math.pi)
            self._beam_cache[key] = (p.norm(dim=-1), torch.round(angle / (2 * math.pi / beams)).long() % beams)
        return self._beam_cache[key]

    def coordinates(self, dtype=torch.float32) -> torch.Tensor:
        """(2, Gh, Gw): each cell's centre x / ahead_m and y / side_m (position for the convolutions)."""
        c = self.cfg
        p = self.centres.to(dtype)
        return torch.stack([p[..., 0] / max(c.ahead_m, c.behind_m), p[..., 1] / c.side_m])


def bicycle(action: torch.Tensor, speed: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """One 0.1 s step of highway-env's kinematic bicycle from the ego's own frame.

    action (N, 2) = steering, acceleration in [−1, 1] (positive steering = left); speed (N, 1)
    m/s → (motion (N, 3) = dx, dy, dyaw of the next pose in the current ego frame, next speed
    (N, 1)). Front-wheel angle δ = steering × 45°, slip β = atan(tan δ / 2); differentiable."""
    delta = action[:, 0].clamp(-1, 1) * MAX_STEERING_RAD
    beta = torch.atan(0.5 * torch.tan(delta))
    v = speed[:, 0]
    motion = torch.stack([v * torch.cos(beta) * DT, v * torch.sin(beta) * DT,
                          v * torch.sin(beta) / (WHEELBASE_M / 2) * DT], dim=-1)
    next_speed = (speed + action[:, 1:2].clamp(-1, 1) * ACCELERATION_RANGE * DT).clamp(0.0, MAX_SPEED)
    return motion, next_speed


def planar_motion(ego_motion: torch.Tensor) -> torch.Tensor:
    """The planar part (..., 3) = dx, dy, dyaw of recorded 6-DoF ego-motion (..., 6)."""
    return ego_motion[..., [0, 1, 5]]


def bev_points(size: int, resolution: float, ego_row: float) -> torch.Tensor:
    """Ego points (size, size, 2) of a BEV raster's pixel centres (``BEVConfig.ego_to_pixel``
    inverted)."""
    i = torch.arange(size, dtype=torch.float32) + 0.5
    x = (ego_row * size - i) * resolution  # by row
    y = (size / 2.0 - i) * resolution  # by column
    xx, yy = torch.meshgrid(x, y, indexing="ij")
    return torch.stack([xx, yy], dim=-1)

"""Reading scene-grid latents (``DecoderSpec.layout == "bev"``), shared by the decoders.

A grid latent z (B, T, L) is the flat concatenation of s_t (state_channels × rows × cols) and
H_{t-1} (history_channels × rows × cols) on the ego-centred grid ``spec.grid`` describes
(``wmgen.model.grid``). ``GridReader`` turns it into a feature grid and looks it up where a
decoder draws:

* ``at_bev``: at every BEV pixel's ground point — the BEV head is spatially aligned with the grid;
* ``at_cameras``: at every camera pixel's ground point, where its ray meets the ground (the lift
  run in reverse), with a mask of the pixels whose ray meets the ground inside the grid; sky and
  far field have none, and come from ``summary``, a pooled code of the whole grid.
"""

from __future__ import annotations

import torch
from torch import nn
from wmgen.decoders.base import DecoderSpec

from wmgen.model.grid import GridConfig, GridGeometry, bev_points


def grid_config(spec: DecoderSpec) -> GridConfig:
    """The grid geometry of a ``bev``-layout spec."""
    g = spec.grid
    return GridConfig(cell_m=g["cell_m"], ahead_m=g["ahead_m"], behind_m=g["behind_m"], side_m=g["side_m"],
                      state_channels=g["state_channels"], history_channels=g["history_channels"])


class GridReader(nn.Module):
    """Flat grid latents → a feature grid (N, D, Gh, Gw) and its lookups."""

    def __init__(self, spec: DecoderSpec, channels: int) -> None:
        super().__init__()
        cfg = grid_config(spec)
        want = (cfg.state_channels + cfg.history_channels) * cfg.cells
        if spec.latent_dim != want:
            raise ValueError(f"decoder spec: latent_dim {spec.latent_dim} does not match its grid "
                             f"({cfg.state_channels} + {cfg.history_channels} channels × {cfg.rows} × {cfg.cols} = {want})")
        if len(spec.grid["cameras"]) != spec.num_cameras:
            raise ValueError(f"decoder spec: grid.cameras has {len(spec.grid['cameras'])} entries for "
                             f"{spec.num_cameras} cameras")
        self.cfg, self.channels = cfg, channels
        self.geometry = GridGeometry(cfg)
        self.trunk = nn.Sequential(
            nn.Conv2d(cfg.state_channels + cfg.history_channels, channels, 3, padding=1), nn.LeakyReLU(0.2),
            nn.Conv2d(channels, channels, 3, padding=2, dilation=2), nn.LeakyReLU(0.2),
            nn.Conv2d(channels, channels, 3, padding=1), nn.LeakyReLU(0.2),
        )
        g = spec.grid
        self.register_buffer("bev_xy", bev_points(spec.bev_size, g["bev_resolution"], g["bev_ego_row"])[None],
                             persistent=False)  # (1, Hb, Wb, 2)
        k = torch.tensor([c["intrinsics"] for c in g["cameras"]], dtype=torch.float32)
        t = torch.tensor([c["extrinsics"] for c in g["cameras"]], dtype=torch.float32)
        xy, ground = self.geometry.ground_points(k, t, spec.image_height, spec.image_width)
        self.register_buffer("cam_xy", xy, persistent=False)  # (NCAM, H, W, 2)
        self.register_buffer("cam_ground", ground.float()[:, None], persistent=False)  # (NCAM, 1, H, W)

    @property
    def summary_dim(self) -> int:
        return 2 * self.channels

    @property
    def camera_channels(self) -> int:
        return self.cam_xy.shape[0] * (self.channels + 1)

    def features(self, z: torch.Tensor) -> torch.Tensor:
        """z (B, T, L) → (B·T, D, Gh, Gw)."""
        c = self.cfg
        x = z.reshape(-1, c.state_channels + c.history_channels, c.rows, c.cols)
        return self.trunk(x)

    def summary(self, f: torch.Tensor) -> torch.Tensor:
        """(N, D, Gh, Gw) → (N, 2D): the mean and the maximum over the cells."""
        return torch.cat([f.mean(dim=(2, 3)), f.amax(dim=(2, 3))], dim=-1)

    def at_bev(self, f: torch.Tensor) -> torch.Tensor:
        """(N, D, Gh, Gw) → (N, D, Hb, Wb) at the BEV pixels' centres."""
        return self.geometry.sample(f, self.bev_xy.expand(f.shape[0], -1, -1, -1))

    def at_cameras(self, f: torch.Tensor) -> torch.Tensor:
        """(N, D, Gh, Gw) → (N, NCAM·(D + 1), H, W): per camera the features at each pixel's ground
        point (zero where its ray misses the grid) and the mask of the pixels that meet it."""
        n = f.shape[0]
        maps = []
        for xy, ground in zip(self.cam_xy, self.cam_ground):
            m = ground[None].expand(n, -1, -1, -1)
            maps += [self.geometry.sample(f, xy[None].expand(n, -1, -1, -1)) * m, m]
        return torch.cat(maps, dim=1)


class AlignedBEVHead(nn.Module):
    """Grid features at the BEV pixels (N, D, Hb, Wb) → class logits (N, C, Hb, Wb)."""

    def __init__(self, channels: int, classes: int, size: int, data_prior: bool = False) -> None:
        super().__init__()
        self.net = nn.Sequential(
            nn.Conv2d(channels, channels, 3, padding=1), nn.LeakyReLU(0.2),
            nn.Conv2d(channels, channels, 3, padding=1), nn.LeakyReLU(0.2),
            nn.Conv2d(channels, classes, 1),
        )
        self.prior = nn.Parameter(torch.zeros(1, classes, size, size)) if data_prior else None

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = self.net(x)
        return y if self.prior is None else y + self.prior


"""The sensor suite of a drive: every camera, the semantic BEV, the route raster and the
optional range scan.

``SensorSuite.render`` is the only entry point the drive recorder needs. All
per-camera work that does not change per frame (pixel rays, ground points,
per-appearance backgrounds) is done once here; the road's derived rasters are
cached by the identity of ``scene.road`` (see ``wmgen.sim.geometry``).
"""

from __future__ import annotations

import numpy as np

from wmgen.sim.appearance import Appearance, get_appearance
from wmgen.sim.bev import render_bev, render_route
from wmgen.sim.camera import CameraRenderer
from wmgen.sim.config import SensorConfig
from wmgen.sim.geometry import ground_raster
from wmgen.sim.range_sensor import render_range
from wmgen.sim.state import SceneState


def raster_cell_for(config: SensorConfig) -> float:
    """Cell size [m] of the camera's road raster: finer for bigger images."""
    width = max(c.width for c in config.cameras)
    return 0.1 if width <= 128 else 0.05


class SensorSuite:
    """Renders ``{"rgb", "bev", "route"}``, plus ``{"range", "range_rate"}`` when the config has a
    range sensor, for one SensorConfig."""

    def __init__(self, config: SensorConfig) -> None:
        self.config = config
        self.raster_cell = raster_cell_for(config)
        self.cameras = [CameraRenderer(c, self.raster_cell) for c in config.cameras]
        self.intrinsics = np.stack([c.intrinsics() for c in config.cameras]).astype(np.float32)  # (NCAM, 3, 3)
        self.extrinsics = np.stack([c.extrinsics() for c in config.cameras]).astype(np.float32)  # (NCAM, 4, 4)

    def render(self, scene: SceneState, appearance: Appearance | str, rng: np.random.Generator) -> dict[str, np.ndarray]:
        """One frame: rgb (NCAM, H, W, 3) uint8, bev (Hb, Wb) uint8 classes, route (Hb, Wb) uint8 {0, 1};
        with a range sensor also range (beams,) float32 [m] and range_rate (beams,) float32 [m/s]."""
        app = get_appearance(appearance) if isinstance(appearance, str) else appearance
        if not isinstance(app, Appearance):
            raise ValueError(f"render: appearance must be an Appearance or a name, got {type(appearance).__name__}")
        raster = ground_raster(scene.road, self.raster_cell)
        rgb = np.stack([cam.render(scene, raster, app, rng) for cam in self.cameras])  # (NCAM, H, W, 3)
        out = {
            "rgb": rgb,
            "bev": render_bev(self.config.bev, scene),
            "route": render_route(self.config.bev, scene),
        }
        if self.config.range is not None:  # its noise is drawn after the cameras': their noise stays the same
            out.update(render_range(self.config.range, scene, rng))
        return out

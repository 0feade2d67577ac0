"""Appearance variants ("weathers") of the camera image: palette, lighting, fog, noise.

They stand in for CARLA's weathers: the geometry of a frame is
the same under every appearance, only its look changes. ``TRAIN_APPEARANCES``
are used for collection; ``HELDOUT_APPEARANCES`` look clearly different and are
kept for evaluation. Colours are RGB in 0..255.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

RGB = tuple[float, float, float]


@dataclass(frozen=True)
class Appearance:
    """How the camera sees the world (all fields are plain data)."""

    name: str
    sky_zenith: RGB  # sky colour straight up
    sky_horizon: RGB  # sky colour at the horizon; distant ground fades into it
    ground: RGB  # off-road
    asphalt: RGB  # road surface
    marking: RGB  # lane markings and road-edge lines
    vehicle_colors: tuple[RGB, ...]  # body palette, picked per vehicle id
    sun_elevation_deg: float = 45.0  # sun height above the horizon
    sun_azimuth_deg: float = 30.0  # sun direction in W, counter-clockwise from +x
    ambient: float = 0.45  # light reaching every surface
    diffuse: float = 0.6  # Lambertian sun term
    fog_density: float = 0.0  # extinction per metre: weight 1 - exp(-density * distance)
    fog_color: RGB = (200.0, 200.0, 200.0)
    headlight: float = 0.0  # extra light near the ego, fading over ~30 m (night)
    noise_sigma: float = 2.0  # Gaussian sensor noise, 0..255 units

    def __post_init__(self) -> None:
        if not self.vehicle_colors:
            raise ValueError(f"appearance {self.name!r}: vehicle_colors must not be empty")
        if self.fog_density < 0 or self.noise_sigma < 0:
            raise ValueError(f"appearance {self.name!r}: fog_density and noise_sigma must be >= 0")

    @property
    def sun_direction(self) -> tuple[float, float, float]:
        """Unit vector towards the sun in W (x, y, z up)."""
        el, az = math.radians(self.sun_elevation_deg), math.radians(self.sun_azimuth_deg)
        return (math.cos(el) * math.cos(az), math.cos(el) * math.sin(az), math.sin(el))


_CARS: tuple[RGB, ...] = (
    (200, 40, 40), (40, 80, 190), (230, 230, 225), (30, 30, 35), (150, 150, 155),
    (230, 180, 40), (40, 140, 70), (120, 60, 150), (210, 110, 40), (90, 160, 200),
)

APPEARANCES: dict[str, Appearance] = {
    a.name: a
    for a in (
        Appearance(
            name="clear", sky_zenith=(70, 130, 215), sky_horizon=(185, 210, 235),
            ground=(90, 140, 70), asphalt=(85, 85, 90), marking=(235, 235, 230),
            vehicle_colors=_CARS, sun_elevation_deg=50, sun_azimuth_deg=35,
            ambient=0.5, diffuse=0.6, fog_density=0.002, fog_color=(185, 210, 235), noise_sigma=1.5,
        ),
        Appearance(
            name="overcast", sky_zenith=(150, 155, 165), sky_horizon=(195, 198, 202),
            ground=(95, 115, 85), asphalt=(95, 95, 98), marking=(215, 215, 210),
            vehicle_colors=_CARS, sun_elevation_deg=70, sun_azimuth_deg=0,
            ambient=0.75, diffuse=0.25, fog_density=0.006, fog_color=(195, 198, 202), noise_sigma=2.5,
        ),
        Appearance(
            name="dusk", sky_zenith=(60, 60, 120), sky_horizon=(240, 150, 90),
            ground=(80, 95, 60), asphalt=(75, 70, 75), marking=(225, 210, 190),
            vehicle_colors=_CARS, sun_elevation_deg=8, sun_azimuth_deg=-150,
            ambient=0.4, diffuse=0.7, fog_density=0.004, fog_color=(220, 150, 110), noise_sigma=3.0,
        ),
        Appearance(
            name="haze", sky_zenith=(175, 180, 170), sky_horizon=(215, 210, 190),
            ground=(130, 135, 95), asphalt=(110, 108, 105), marking=(225, 225, 215),
            vehicle_colors=_CARS, sun_elevation_deg=35, sun_azimuth_deg=120,
            ambient=0.6, diffuse=0.4, fog_density=0.015, fog_color=(215, 210, 190), noise_sigma=2.0,
        ),
        # held out: not seen in training
        Appearance(
            name="night", sky_zenith=(5, 8, 20), sky_horizon=(25, 30, 50),
            ground=(40, 50, 40), asphalt=(45, 45, 55), marking=(200, 200, 190),
            vehicle_colors=_CARS, sun_elevation_deg=30, sun_azimuth_deg=90,
            ambient=0.12, diffuse=0.08, fog_density=0.01, fog_color=(20, 24, 40),
            headlight=1.1, noise_sigma=6.0,
        ),
        Appearance(
            name="dense_fog", sky_zenith=(200, 202, 205), sky_horizon=(215, 216, 218),
            ground=(110, 120, 105), asphalt=(105, 105, 108), marking=(225, 225, 225),
            vehicle_colors=_CARS, sun_elevation_deg=60, sun_azimuth_deg=0,
            ambient=0.8, diffuse=0.2, fog_density=0.07, fog_color=(215, 216, 218), noise_sigma=3.0,
        ),
    )
}

TRAIN_APPEARANCES: tuple[str, ...] = ("clear", "overcast", "dusk", "haze")
HELDOUT_APPEARANCES: tuple[str, ...] = ("night", "dense_fog")


def get_appearance(name: str) -> Appearance:
    """The registered Appearance called ``name``."""
    try:
        return APPEARANCES[name]
    except KeyError:
        raise ValueError(f"unknown appearance {name!r}; known: {sorted(APPEARANCES)}") from None

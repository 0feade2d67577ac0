"""Camera: projection by hand, boxes and occlusion, full coverage, determinism, appearances."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest
from _sensor_scenes import scene, straight_road

from wmgen.sim.appearance import APPEARANCES, HELDOUT_APPEARANCES, TRAIN_APPEARANCES, get_appearance
from wmgen.sim.camera import bev_cells_in_view, project_points, vehicle_colors
from wmgen.sim.config import SENSOR_PRESETS, CameraConfig, SensorConfig
from wmgen.sim.sensors import SensorSuite
from wmgen.sim.state import RoadGeometry

LEVEL = CameraConfig(width=64, height=64, fov_deg=90.0, position=(0.5, 0.0, 1.6), rotation_deg=(0.0, 0.0, 0.0))
RED, BLUE = (250.0, 0.0, 0.0), (0.0, 0.0, 250.0)
# flat lighting, no fog, no noise: colours can be checked exactly
FLAT = replace(get_appearance("clear"), name="flat", ambient=1.0, diffuse=0.0, fog_density=0.0, noise_sigma=0.0,
               vehicle_colors=(RED, BLUE), ground=(0, 200, 0), asphalt=(100, 100, 100), marking=(255, 255, 255),
               sky_zenith=(100, 150, 250), sky_horizon=(150, 200, 250))


def ids_with(color_index: int) -> int:
    """A vehicle id whose palette entry (of 2) is color_index."""
    cols = vehicle_colors(np.arange(50), np.array([RED, BLUE]))
    return int(np.flatnonzero(np.argmax(cols, axis=1) == (0 if color_index == 0 else 2))[0])


def render(sc, cam=LEVEL, app=FLAT, seed=0):
    suite = SensorSuite(SensorConfig(cameras=(cam,)))
    return suite.render(sc, app, np.random.default_rng(seed))["rgb"][0]


def test_project_points_by_hand():
    # level camera at (0.5, 0, 1.6), f = 32 px, centre (32, 32); x right = -y_ego, y down = -z_ego
    pts = np.array([[10.5, 0.0, 1.6], [10.5, 2.0, 1.6], [10.5, 0.0, 0.6], [-5.0, 0.0, 1.6]])
    pix, depth = project_points(LEVEL, pts)
    np.testing.assert_allclose(pix[:3], [[32.0, 32.0], [25.6, 32.0], [32.0, 35.2]], atol=1e-9)
    np.testing.assert_allclose(depth, [10.0, 10.0, 10.0, -5.5], atol=1e-9)
    assert np.isnan(pix[3]).all()  # behind the camera
    # pitched 8° down: a point on the optical axis lands on the principal point
    cam = CameraConfig(width=64, height=64, rotation_deg=(0.0, 8.0, 0.0))
    p = np.array(cam.position) + 20.0 * np.array([math.cos(math.radians(8)), 0.0, -math.sin(math.radians(8))])
    pix, depth = project_points(cam, p[None])
    np.testing.assert_allclose(pix[0], [32.0, 32.0], atol=1e-9)
    np.testing.assert_allclose(depth[0], 20.0, atol=1e-9)


def test_box_ahead_covers_centre_and_left_is_left():
    img = render(scene(vehicles_ego=[(15.0, 0.0, 0.0, 5.0, 2.0)], ids=[ids_with(0)]))
    # the box spans rows from its top edge (z=1.5) to its bottom edge (z=0) at x=12.5
    (c_top, r_top), (c_bot, r_bot) = project_points(LEVEL, np.array([[12.5, 0.0, 1.5], [12.5, 0.0, 0.0]]))[0]
    assert math.floor(r_top) <= 32 < math.floor(r_bot)
    face = img[int(r_top) + 1 : int(r_bot), 30:34]  # (rows, 4, 3)
    assert (face[..., 0] > 150).all() and (face[..., 2] < 60).all()  # red body
    # the same box 6 m to the left of the ego shows up in the left half
    img = render(scene(vehicles_ego=[(15.0, 6.0, 0.0, 5.0, 2.0)], ids=[ids_with(0)]))
    red = (img[..., 0] > 150) & (img[..., 1] < 80)
    cols = np.flatnonzero(red.any(axis=0))
    assert len(cols) and cols.max() < 32


def test_nearer_box_occludes_farther_in_any_order():
    near = (10.0, 0.0, 0.0, 5.0, 2.0)
    far = (25.0, 0.0, 0.0, 5.0, 2.0)
    ids = [ids_with(0), ids_with(1)]  # near red, far blue
    high = replace(LEVEL, position=(0.5, 0.0, 3.0))  # looks down on the roofs
    a = render(scene(vehicles_ego=[near, far], ids=ids), cam=high)
    b = render(scene(vehicles_ego=[far, near], ids=ids[::-1]), cam=high)
    np.testing.assert_array_equal(a, b)  # z-buffer, not drawing order
    (_, r_near_top), = project_points(high, np.array([[7.5, 0.0, 1.5]]))[0]
    centre = a[int(r_near_top) + 2 :, 31:33]
    assert (centre[..., 0] > 150).any() and not ((centre[..., 2] > 150) & (centre[..., 0] < 60)).any()
    # the far box's back shows above the near box's roof, and is blue there
    (_, r_far_top), = project_points(high, np.array([[22.5, 0.0, 1.5]]))[0]
    (_, r_near_roof_end), = project_points(high, np.array([[12.5, 0.0, 1.5]]))[0]
    strip = a[math.ceil(r_far_top) : math.floor(r_near_roof_end), 31:33]  # pixel centres on the far back only
    assert strip.size and ((strip[..., 2] > 150) & (strip[..., 0] < 60)).all()


def test_every_pixel_written_sky_and_ground():
    sc = scene(vehicles_ego=[(8.0, 3.0, 0.4, 5.0, 2.0), (30.0, -4.0, 0.0, 12.0, 2.5)], road=straight_road())
    img = render(sc, cam=CameraConfig(width=48, height=40, rotation_deg=(0, 8, 0)))
    assert img.shape == (40, 48, 3)
    assert (img.max(axis=-1) >= 20).all()  # every colour in FLAT is bright: nothing left at black
    assert img[0, 24, 2] > 200 and img[0, 24, 1] > 100  # sky at the top
    np.testing.assert_array_equal(img[-1, 24], [100, 100, 100])  # asphalt under the ego


def test_road_marking_and_offroad_pixels():
    # a 1 m wide strip under the ego with solid edges, and a lone dash 2 m to the right (off road)
    road = RoadGeometry(surfaces=[np.array([[-50, 0.5], [200, 0.5], [200, -0.5], [-50, -0.5]])],
                        solid_lines=[np.array([[-50, 0.5], [200, 0.5]]), np.array([[-50, -0.5], [200, -0.5]])],
                        dashes=np.array([[[0.0, -2.0], [50.0, -2.0]]]))
    cam = CameraConfig(width=64, height=64, rotation_deg=(0, 8, 0))
    img = render(scene(road=road), cam=cam)
    np.testing.assert_array_equal(img[-1, 32], [100, 100, 100])
    # bottom corners: the ground there is > 1 m to the side (by the pinhole model), off road
    ground = np.array([[1.7, 1.2, 0.0], [1.7, -1.2, 0.0]])
    pix, _ = project_points(cam, ground)
    assert pix[0, 0] > 0 and pix[1, 0] < 64 and pix[:, 1].min() > 63  # the corners see even further out
    np.testing.assert_array_equal(img[-1, 0], [0, 200, 0])
    np.testing.assert_array_equal(img[-1, -1], [0, 200, 0])
    assert (img[-10:].reshape(-1, 3) == 255).all(axis=1).any()  # white paint near the bottom


def test_determinism_and_noise_seed():
    sc = scene(vehicles_ego=[(12.0, 2.0, 0.1, 5.0, 2.0)])
    suite = SensorSuite(SENSOR_PRESETS["tiny"])
    a = suite.render(sc, "clear", np.random.default_rng(3))
    b = suite.render(sc, "clear", np.random.default_rng(3))
    c = suite.render(sc, "clear", np.random.default_rng(4))
    for k in a:
        np.testing.assert_array_equal(a[k], b[k])
    assert not np.array_equal(a["rgb"], c["rgb"])
    np.testing.assert_array_equal(a["bev"], c["bev"])


def test_suite_outputs_and_calibration():
    cams = (CameraConfig(name="front"), CameraConfig(name="left", rotation_deg=(0, 8, 60)))
    suite = SensorSuite(SensorConfig(cameras=cams))
    out = suite.render(scene(), "overcast", np.random.default_rng(0))
    assert out["rgb"].shape == (2, 64, 64, 3) and out["rgb"].dtype == np.uint8
    assert out["bev"].shape == (64, 64) and out["route"].shape == (64, 64)
    assert suite.intrinsics.shape == (2, 3, 3) and suite.intrinsics.dtype == np.float32
    assert suite.extrinsics.shape == (2, 4, 4) and suite.extrinsics.dtype == np.float32
    np.testing.assert_allclose(suite.extrinsics[1], cams[1].extrinsics(), atol=1e-6)
    with pytest.raises(ValueError, match="known"):
        suite.render(scene(), "sunny-ish", np.random.default_rng(0))


def test_heldout_appearances_differ_from_training():
    assert set(TRAIN_APPEARANCES).isdisjoint(HELDOUT_APPEARANCES) and len(APPEARANCES) >= 6
    assert set(TRAIN_APPEARANCES) | set(HELDOUT_APPEARANCES) <= set(APPEARANCES)
    sc = scene(vehicles_ego=[(12.0, 2.0, 0.1, 5.0, 2.0), (25.0, -4.0, 0.0, 5.0, 2.0)])
    suite = SensorSuite(SENSOR_PRESETS["small"])
    imgs = {n: suite.render(sc, n, np.random.default_rng(0))["rgb"].astype(np.float32) for n in APPEARANCES}
    for h in HELDOUT_APPEARANCES:
        for t in TRAIN_APPEARANCES:
            assert np.abs(imgs[h] - imgs[t]).mean() > 20.0, (h, t)
    with pytest.raises(ValueError, match="clear"):
        get_appearance("nope")


def test_small_far_sees_the_car_the_expert_brakes_for():
    # research/expert_lookahead.py: on the highway the car the expert brakes for is a median
    # 57 m ahead. "small" draws it ~1 px wide and its BEV ends 24 m ahead; "small-far" must show it.
    car = [(57.0, 0.0, 0.0, 5.0, 2.0)]
    for name, far_sighted in (("small", False), ("small-far", True)):
        suite = SensorSuite(SENSOR_PRESETS[name])
        with_car = suite.render(scene(vehicles_ego=car, ids=[ids_with(0)]), FLAT, np.random.default_rng(0))
        empty = suite.render(scene(), FLAT, np.random.default_rng(0))
        changed = np.abs(with_car["rgb"].astype(int) - empty["rgb"].astype(int)).max(axis=-1) > 30  # (cams, H, W)
        cols = changed.any(axis=1).sum(axis=-1).max()  # widest view of the car over the cameras
        assert (cols >= 3) if far_sighted else (cols <= 1), (name, cols)
        assert (with_car["bev"] == 3).any() == far_sighted, name
    far = SENSOR_PRESETS["small-far"]
    assert far.bev.ego_row * far.bev.extent_m >= 60.0 and len(far.cameras) == 2


def test_bev_cells_in_view_are_the_ones_the_camera_draws():
    # small: 64 px BEV at 0.5 m/px, ego at row 48; a car is in the camera image exactly when
    # bev_cells_in_view marks its cell (the renderer, not the mask, decides what is drawn)
    sensors = SENSOR_PRESETS["small"]
    ground = bev_cells_in_view(sensors)
    roof = bev_cells_in_view(sensors, 1.5)
    assert ground.shape == (64, 64) and 0.3 < ground.mean() < 0.7
    suite = SensorSuite(sensors)
    empty = suite.render(scene(), FLAT, np.random.default_rng(0))["rgb"].astype(int)
    for x, y in [(15.0, 0.0), (10.0, 8.0), (20.0, -12.0), (0.0, 6.0), (-6.0, 0.0), (5.0, 12.0)]:
        row, col = (int(v) for v in np.floor(sensors.bev.ego_to_pixel(np.array([x, y]))[::-1]))
        car = scene(vehicles_ego=[(x, y, 0.0, 1.0, 1.0)], ids=[ids_with(0)])
        drawn = (np.abs(suite.render(car, FLAT, np.random.default_rng(0))["rgb"].astype(int) - empty) > 30).any()
        assert drawn == roof[row, col], (x, y)
        if not drawn:
            assert not ground[row, col], (x, y)
    # ahead is in view, beside and behind the ego are not; a second camera looking back adds behind
    assert ground[10, 32] and not ground[48, 5] and not ground[60, 32]
    back = replace(sensors, cameras=(*sensors.cameras, CameraConfig(name="back", rotation_deg=(0.0, 8.0, 180.0),
                                                                      position=(-0.5, 0.0, 1.6))))
    assert bev_cells_in_view(back)[60, 32] and (bev_cells_in_view(back) >= ground).all()

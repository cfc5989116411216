"""Ray-cast rendering: occlusion, visibility levels, the LiDAR seeing the same boxes."""

import numpy as np

from oebevseg_core.rig import build_rig
from oebevseg_core.synth.render import render_camera
from oebevseg_core.synth.sensors import lidar_sweep
from oebevseg_core.synth.tables import visibility_level
from oebevseg_core.synth.world import KIND_VEHICLE, make_scene


def _world_with(boxes):
    """A scene whose actors are exactly ``boxes``: (x, y, (w, l, h)) in the road frame."""
    w = make_scene(0, 0, 2, 0, 0, 0)
    n = len(boxes)
    a = w.actors
    a.kind = np.full(n, KIND_VEHICLE)
    a.category = ["vehicle.car"] * n
    a.xy0 = np.array([[x, y] for x, y, _ in boxes], dtype=float)
    a.speed, a.yaw = np.zeros(n), np.zeros(n)
    a.size = np.array([s for _, _, s in boxes], dtype=float)
    a.color = np.full((n, 3), 0.5)
    a.reflectivity = np.full(n, 0.5)
    a.annotated, a.parked = np.ones(n, bool), np.zeros(n, bool)
    w.ego_speed, w.ego_y = 0.0, 0.0
    return w


def test_occluded_vehicle_gets_visibility_level_one():
    # A car 12 m ahead, a bus right in front of the ego hiding it, a car off to the side.
    world = _world_with([(14.0, 0.0, (1.9, 4.5, 1.5)), (7.0, 0.0, (2.5, 3.0, 3.5)),
                         (12.0, 8.0, (1.9, 4.5, 1.5))])
    cam = build_rig(640, 360)[1]  # CAM_FRONT
    assert cam.channel == "CAM_FRONT"
    r = render_camera(world, world.t0_us, cam.ego_T_sensor, cam.intrinsic, 640, 360,
                      np.random.default_rng(0))
    frac = r.visible / np.maximum(r.unoccluded, 1)
    assert r.unoccluded[0] > 500 and frac[0] < 0.05
    assert visibility_level(frac[0]) == "1"
    assert frac[1] == 1.0 and visibility_level(frac[1]) == "4"
    assert frac[2] == 1.0 and r.unoccluded[2] > 500
    # Instance ids are exactly where the visible pixels are.
    assert (r.ids == 2).sum() == r.visible[1]


def test_lidar_hits_the_box_it_should():
    world = _world_with([(10.0, 0.0, (2.0, 4.0, 1.6))])
    lid = [m for m in build_rig(64, 36) if m.channel == "LIDAR_TOP"][0]
    pts = lidar_sweep(world, world.t0_us, lid.ego_T_sensor, 32, 1084, np.random.default_rng(0))
    ego = pts[:, :3] @ lid.ego_T_sensor[:3, :3].T + lid.ego_T_sensor[:3, 3]
    on_car = (np.abs(ego[:, 0] - 10.0) <= 2.05) & (np.abs(ego[:, 1]) <= 1.05) & (ego[:, 2] > 0.2)
    assert on_car.sum() > 50
    # Nothing lies behind the car's front face within its width (it is solid).
    behind = (ego[:, 0] > 8.2) & (ego[:, 0] < 20) & (np.abs(ego[:, 1]) < 0.8) & (ego[:, 2] < 1.0)
    assert (behind & ~on_car).sum() == 0
    assert set(np.unique(pts[:, 4]).astype(int)) <= set(range(32))

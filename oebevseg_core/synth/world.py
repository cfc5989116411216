"""The synthetic world of one scene: a street, the ego's drive, actors and their motion.

Everything is a yawed box on a flat ground (z = 0) in a scene-local *road frame* (x along the
street, y to its left); ``global_T_road`` places the street in the nuScenes global frame.
Actors move at constant velocity, so the state at any timestamp is exact, and the same state
feeds the cameras, the LiDAR, the radars and the annotations.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

# Fine nuScenes vehicle categories (the eight classes of the paper's "vehicle" superclass):
# (name, sampling weight, (width, length, height) mean in metres, relative size jitter).
VEHICLE_CATEGORIES = (
    ("vehicle.car", 0.50, (1.95, 4.60, 1.70), 0.08),
    ("vehicle.truck", 0.10, (2.50, 7.00, 2.90), 0.15),
    ("vehicle.bus.rigid", 0.05, (2.90, 11.0, 3.50), 0.08),
    ("vehicle.bus.bendy", 0.02, (2.90, 17.0, 3.40), 0.05),
    ("vehicle.trailer", 0.04, (2.80, 10.0, 3.60), 0.15),
    ("vehicle.construction", 0.04, (2.80, 6.40, 3.10), 0.15),
    ("vehicle.emergency.ambulance", 0.02, (2.20, 6.20, 2.60), 0.05),
    ("vehicle.emergency.police", 0.03, (2.00, 5.00, 1.80), 0.05),
    ("vehicle.motorcycle", 0.10, (0.80, 2.10, 1.50), 0.10),
    ("vehicle.bicycle", 0.10, (0.60, 1.70, 1.30), 0.10),
)
DISTRACTOR_SIZES = {
    "human.pedestrian.adult": (0.65, 0.70, 1.75),
    "movable_object.barrier": (2.40, 0.50, 1.00),
    "movable_object.trafficcone": (0.40, 0.40, 0.80),
}
# Box kinds; their order is the shading/material table index.
KIND_VEHICLE, KIND_PEDESTRIAN, KIND_BARRIER, KIND_CONE, KIND_BUILDING = range(5)

LANE_WIDTH = 3.5
ROAD_HALF_WIDTH = 2 * LANE_WIDTH
PARKING_Y = 8.5
SIDEWALK = (10.0, 13.0)
BUILDING_START = 20.0  # the paper's layering: road near, buildings from ~20 m, sky beyond
MAP_MARGIN_M = 60.0
TIMES_OF_DAY = ("day", "overcast", "dusk", "night")


@dataclass
class Actors:
    """Actor table, one row per box, all in the road frame (see module docstring)."""

    kind: np.ndarray  # int (N,)
    category: list  # str, nuScenes category name ("" for buildings)
    xy0: np.ndarray  # (N, 2) position at the scene's first keyframe time
    speed: np.ndarray  # (N,) m/s along the heading
    yaw: np.ndarray  # (N,) heading in the road frame
    size: np.ndarray  # (N, 3) nuScenes (width, length, height)
    color: np.ndarray  # (N, 3) float RGB 0..1
    reflectivity: np.ndarray  # (N,) LiDAR intensity scale 0..1
    annotated: np.ndarray  # bool (N,): gets nuScenes annotations
    parked: np.ndarray  # bool (N,)

    def __len__(self) -> int:
        return len(self.kind)


@dataclass
class Look:
    """Per-scene appearance, written into the scene description."""

    time_of_day: str
    rain: float
    sun_dir: np.ndarray  # unit vector towards the sun (road frame, z up)
    brightness: float
    road_color: np.ndarray
    sidewalk_color: np.ndarray
    grass_color: np.ndarray
    sky_horizon: np.ndarray
    sky_zenith: np.ndarray
    texture_seed: int


@dataclass
class SceneWorld:
    """One scene: where the street is, how the ego drives, who is around, how it looks."""

    index: int
    name: str
    global_T_road: np.ndarray  # 4x4
    t0_us: int  # first keyframe timestamp
    ego_speed: float
    ego_y: float
    cross_street_x: float | None
    actors: Actors
    look: Look

    def map_extent_road(self) -> tuple[float, float, float]:
        """(x_lo, x_hi, half_width) of the mapped area in the road frame."""
        xs = self.actors.xy0[:, 0]
        return xs.min() - MAP_MARGIN_M, xs.max() + MAP_MARGIN_M, MAP_MARGIN_M

    def ego_pose_road(self, t_us: int) -> tuple[np.ndarray, float]:
        """Ego (x, y, z) and yaw in the road frame at time ``t_us``."""
        dt = (t_us - self.t0_us) * 1e-6
        return np.array([self.ego_speed * dt, self.ego_y, 0.0]), 0.0

    def global_T_ego(self, t_us: int) -> np.ndarray:
        xyz, yaw = self.ego_pose_road(t_us)
        T = np.eye(4)
        c, s = np.cos(yaw), np.sin(yaw)
        T[:3, :3] = [[c, -s, 0], [s, c, 0], [0, 0, 1]]
        T[:3, 3] = xyz
        return self.global_T_road @ T

    def boxes_road(self, t_us: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Actor box centres (N, 3), yaws (N,), velocities (N, 3), road frame, at ``t_us``."""
        dt = (t_us - self.t0_us) * 1e-6
        a = self.actors
        heading = np.stack([np.cos(a.yaw), np.sin(a.yaw)], axis=1)
        vel = heading * a.speed[:, None]
        centers = np.concatenate([a.xy0 + vel * dt, a.size[:, 2:3] / 2], axis=1)
        return centers, a.yaw.copy(), np.concatenate([vel, np.zeros((len(a), 1))], axis=1)

    def boxes_global(self, t_us: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Actor box centres, yaws and velocities in the nuScenes global frame at ``t_us``."""
        c, yaw, v = self.boxes_road(t_us)
        R, t = self.global_T_road[:3, :3], self.global_T_road[:3, 3]
        road_yaw = np.arctan2(R[1, 0], R[0, 0])
        return c @ R.T + t, yaw + road_yaw, v @ R.T

    def description(self) -> str:
        n_veh = int(np.sum(self.actors.kind == KIND_VEHICLE))
        cross = "cross street" if self.cross_street_x is not None else "straight street"
        return (f"synthetic {cross}, {self.look.time_of_day}, rain {self.look.rain:.2f}, "
                f"ego {self.ego_speed:.1f} m/s, {n_veh} vehicles")


def _vehicle(rng: np.random.Generator) -> tuple[str, np.ndarray]:
    weights = np.array([c[1] for c in VEHICLE_CATEGORIES])
    name, _, mean, jitter = VEHICLE_CATEGORIES[rng.choice(len(weights), p=weights / weights.sum())]
    return name, np.asarray(mean) * (1.0 + jitter * rng.uniform(-1, 1, 3))


def _row_positions(rng, x_lo: float, x_hi: float, lengths, min_gap: float):
    """Place boxes of given lengths along [x_lo, x_hi] without overlap; returns centres."""
    xs, cursor = [], x_lo
    for length in lengths:
        cursor += rng.uniform(min_gap, min_gap + 25.0)
        if cursor + length > x_hi:
            break
        xs.append(cursor + length / 2)
        cursor += length
    return xs


def _look(rng: np.random.Generator) -> Look:
    tod = TIMES_OF_DAY[rng.integers(len(TIMES_OF_DAY))]
    brightness = {"day": 1.0, "overcast": 0.8, "dusk": 0.6, "night": 0.3}[tod]
    sun_el = {"day": 50.0, "overcast": 60.0, "dusk": 8.0, "night": 30.0}[tod]
    sun_az = rng.uniform(0, 2 * np.pi)
    el = np.radians(sun_el)
    horizon = {"day": (0.75, 0.85, 0.95), "overcast": (0.75, 0.76, 0.78),
               "dusk": (0.95, 0.6, 0.4), "night": (0.10, 0.12, 0.2)}[tod]
    zenith = {"day": (0.25, 0.45, 0.85), "overcast": (0.55, 0.57, 0.60),
              "dusk": (0.30, 0.30, 0.55), "night": (0.02, 0.02, 0.06)}[tod]
    jitter = lambda c, s=0.05: np.clip(np.asarray(c) + rng.uniform(-s, s, 3), 0, 1)  # noqa: E731
    return Look(
        time_of_day=tod,
        rain=float(rng.choice([0.0, 0.0, rng.uniform(0.2, 0.7)])),
        sun_dir=np.array([np.cos(el) * np.cos(sun_az), np.cos(el) * np.sin(sun_az), np.sin(el)]),
        brightness=brightness,
        road_color=jitter((0.30, 0.30, 0.32)),
        sidewalk_color=jitter((0.62, 0.60, 0.57)),
        grass_color=jitter((0.30, 0.45, 0.22), 0.08),
        sky_horizon=np.asarray(horizon),
        sky_zenith=np.asarray(zenith),
        texture_seed=int(rng.integers(1 << 30)),
    )


class _ActorList:
    """Actors as they are drawn, one ``add`` each; ``actors()`` packs them."""

    FIELDS = ("kind", "category", "xy0", "speed", "yaw", "size", "color", "reflectivity",
              "annotated", "parked")

    def __init__(self) -> None:
        self.rows: list[tuple] = []

    def add(self, k, c, x, y, v, h, s, col, r, ann, park=False) -> None:
        self.rows.append((k, c, (x, y), v, h, s, col, r, ann, park))

    def actors(self) -> Actors:
        cols = dict(zip(self.FIELDS, zip(*self.rows)))
        dtypes = {"kind": np.int64, "annotated": bool, "parked": bool}
        return Actors(**{k: list(v) if k == "category" else
                         np.asarray(v, dtype=dtypes.get(k, np.float64))
                         for k, v in cols.items()})


def _car_color(rng) -> np.ndarray:
    base = rng.choice([(0.8, 0.8, 0.82), (0.1, 0.1, 0.12), (0.6, 0.05, 0.05),
                       (0.1, 0.2, 0.6), (0.5, 0.5, 0.52), (0.85, 0.75, 0.2)])
    return np.clip(base + rng.uniform(-0.06, 0.06, 3), 0, 1)


def _traffic(rng, acts: _ActorList, x_lo, x_hi, ego_speed, duration, per_lane) -> None:
    """Moving traffic: four lanes, each with one speed so nobody collides."""
    lanes = [(-0.5, 0.0), (-1.5, 0.0), (0.5, np.pi), (1.5, np.pi)]
    for li, (lane, heading) in enumerate(lanes):
        y = lane * LANE_WIDTH
        v = ego_speed if li == 0 else float(rng.uniform(0, 14) * (rng.random() > 0.15))
        drawn = [_vehicle(rng) for _ in range(per_lane)]
        xs = _row_positions(rng, x_lo, x_hi, [s[1] for _, s in drawn], 4.0)
        for (name, s), x in zip(drawn, xs):
            if li == 0 and abs(x) < s[1] / 2 + 6.0:
                continue  # keep the ego's own spot free
            if name == "vehicle.bus.bendy" and li == 0:
                name, s = "vehicle.car", np.array(VEHICLE_CATEGORIES[0][2])
            x0 = x - (v * duration / 2 if heading == 0 else -v * duration / 2)
            acts.add(KIND_VEHICLE, name, x0, y + rng.uniform(-0.3, 0.3), v,
                     heading + rng.normal(0, 0.01), s, _car_color(rng), rng.uniform(0.4, 0.8),
                     True)


def _kerbside(rng, acts: _ActorList, x_lo, x_hi, parked_per_side, pedestrians) -> None:
    """Parked cars at both kerbs, pedestrians walking slowly on the sidewalks, and a
    construction zone of cones and barriers at the road edge."""
    for side in (-1, 1):
        drawn = [_vehicle(rng) for _ in range(parked_per_side)]
        drawn = [(n, s) for n, s in drawn if "bus" not in n and "trailer" not in n]
        for (name, s), x in zip(drawn, _row_positions(rng, x_lo, x_hi, [s[1] for _, s in drawn],
                                                      3.0)):
            acts.add(KIND_VEHICLE, name, x, side * PARKING_Y, 0.0, rng.choice([0.0, np.pi]), s,
                     _car_color(rng), rng.uniform(0.4, 0.8), True, park=True)
    for _ in range(pedestrians):
        side = rng.choice([-1, 1])
        acts.add(KIND_PEDESTRIAN, "human.pedestrian.adult", rng.uniform(x_lo, x_hi),
                 side * rng.uniform(*SIDEWALK), rng.uniform(0, 1.5), rng.choice([0.0, np.pi]),
                 np.asarray(DISTRACTOR_SIZES["human.pedestrian.adult"])
                 * rng.uniform(0.9, 1.1, 3), rng.uniform(0.1, 0.9, 3), 0.5, True)
    zx = rng.uniform(x_lo + 40, x_hi - 40)
    side = rng.choice([-1, 1])
    for i in range(int(rng.integers(3, 8))):
        acts.add(KIND_CONE, "movable_object.trafficcone", zx + 3.0 * i,
                 side * (ROAD_HALF_WIDTH - 0.6), 0.0, 0.0,
                 np.asarray(DISTRACTOR_SIZES["movable_object.trafficcone"]),
                 np.array([1.0, 0.45, 0.05]), 0.9, True)
    for i in range(int(rng.integers(1, 4))):
        acts.add(KIND_BARRIER, "movable_object.barrier", zx + 2.6 * i,
                 side * (ROAD_HALF_WIDTH + 1.2), 0.0, 0.0,
                 np.asarray(DISTRACTOR_SIZES["movable_object.barrier"]),
                 np.array([0.9, 0.9, 0.9]), 0.8, True)


def _buildings(rng, acts: _ActorList, x_lo, x_hi) -> float | None:
    """Buildings from ~20 m on both sides, with gaps and an optional cross street (its x)."""
    cross = float(rng.uniform(10, max(11.0, x_hi - 60))) if rng.random() < 0.5 else None
    for side in (-1, 1):
        x = x_lo - 20
        while x < x_hi + 20:
            length = rng.uniform(10, 30)
            gap = rng.uniform(0, 8)
            cx = x + gap + length / 2
            if cross is None or abs(cx - cross) > length / 2 + ROAD_HALF_WIDTH + 3:
                depth = rng.uniform(8, 20)
                y = side * (BUILDING_START + rng.uniform(0, 6) + depth / 2)
                wall = np.clip(rng.choice([(0.7, 0.65, 0.55), (0.55, 0.3, 0.25),
                                           (0.8, 0.8, 0.78), (0.4, 0.42, 0.45)])
                               + rng.uniform(-0.08, 0.08, 3), 0, 1)
                acts.add(KIND_BUILDING, "", cx, y, 0.0, 0.0,
                         np.array([depth, length, rng.uniform(6, 30)]), wall, 0.3, False)
            x += gap + length
    return cross


def _global_T_road(rng, actors: Actors) -> np.ndarray:
    """The street at a random heading, placed so that its whole area (the map) has positive
    global coordinates, as the devkit's MapMask puts the map origin at global (0, 0)."""
    road_yaw = rng.uniform(-np.pi, np.pi)
    T = np.eye(4)
    T[:3, :3] = [[np.cos(road_yaw), -np.sin(road_yaw), 0], [np.sin(road_yaw), np.cos(road_yaw), 0],
                 [0, 0, 1]]
    ext = actors.xy0[:, 0].min() - MAP_MARGIN_M, actors.xy0[:, 0].max() + MAP_MARGIN_M
    corners = np.array([[x, y] for x in ext for y in (-MAP_MARGIN_M, MAP_MARGIN_M)])
    rotated = corners @ T[:2, :2].T
    T[:2, 3] = -rotated.min(axis=0) + 10.0 + rng.uniform(0, 20, 2)
    return T


def make_scene(index: int, seed: int, samples: int, vehicles_per_lane: int, parked_per_side: int,
               pedestrians: int) -> SceneWorld:
    """Draw one scene from ``seed``; actors cover the ego's whole drive plus 80 m margins.
    The draws happen in a fixed order, so a scene depends only on (seed, index)."""
    rng = np.random.default_rng([seed, index])
    duration = (samples - 1) * 0.5
    ego_speed = float(rng.choice([0.0, rng.uniform(3, 12), rng.uniform(3, 12)]))
    x_lo, x_hi = -90.0, ego_speed * duration + 90.0
    acts = _ActorList()
    _traffic(rng, acts, x_lo, x_hi, ego_speed, duration, vehicles_per_lane)
    _kerbside(rng, acts, x_lo, x_hi, parked_per_side, pedestrians)
    cross = _buildings(rng, acts, x_lo, x_hi)
    actors = acts.actors()
    T = _global_T_road(rng, actors)
    return SceneWorld(
        index=index, name=f"scene-{index + 1:04d}", global_T_road=T,
        t0_us=1_533_000_000_000_000 + index * 3_600_000_000 + int(rng.integers(0, 10**6)),
        ego_speed=ego_speed, ego_y=-LANE_WIDTH / 2, cross_street_x=cross, actors=actors,
        look=_look(rng))

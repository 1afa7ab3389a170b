"""Configuration of the synthetic world: frozen dataclasses with their defaults, and named presets.

A dataset is fully determined by a ``SimConfig`` (which includes the seed): the same config writes the
same bytes. ``PRESETS`` holds the named ones the CLI offers (``vpr-sim --preset``).
"""

from __future__ import annotations

import math
import re
from dataclasses import asdict, dataclass, field, replace

import numpy as np

#: Appearance conditions. Each traversal of the route is driven under one of them.
CONDITIONS = ("day", "dawn", "night", "fog")
#: Seasons change the vegetation (foliage colour and size, bare trees in winter) and the ground.
SEASONS = ("spring", "summer", "autumn", "winter")
#: Cameras on the vehicle: forward, left (90 degrees to the left, as SYNTHIA's Omni_L) and an aerial
#: camera looking straight down from above the vehicle (as AirSim's downward view). Besides these,
#: ``yawN`` is the forward camera turned N whole degrees to the left (``yaw-N``: to the right), N in
#: 1..179: a robot that revisits a place with another heading (``camera_yaw_deg``).
CAMERAS = ("forward", "left", "down")
YAW_CAMERA = re.compile(r"yaw(-?[1-9][0-9]*)")


@dataclass(frozen=True)
class Lighting:
    """How one condition lights and colours the world (colours are linear RGB in [0, 1])."""

    sun_elevation_deg: float
    sun_azimuth_deg: float
    sun_color: tuple[float, float, float]
    ambient: tuple[float, float, float]
    sky_zenith: tuple[float, float, float]
    sky_horizon: tuple[float, float, float]
    shadows: bool = True
    fog_distance: float = math.inf  # metres at which fog leaves 1/e of the surface colour
    fog_color: tuple[float, float, float] = (0.7, 0.7, 0.7)
    lamps_on: bool = False
    lit_windows: float = 0.0  # fraction of windows lit from inside
    noise_sigma: float = 1.5  # sensor noise, in 8-bit grey levels
    exposure: float = 1.0


LIGHTING: dict[str, Lighting] = {
    "day": Lighting(
        sun_elevation_deg=55.0,
        sun_azimuth_deg=35.0,
        sun_color=(1.05, 1.0, 0.92),
        ambient=(0.32, 0.36, 0.45),
        sky_zenith=(0.25, 0.45, 0.85),
        sky_horizon=(0.7, 0.8, 0.95),
    ),
    "dawn": Lighting(
        sun_elevation_deg=7.0,
        sun_azimuth_deg=100.0,
        sun_color=(1.1, 0.6, 0.3),
        ambient=(0.2, 0.18, 0.25),
        sky_zenith=(0.25, 0.3, 0.55),
        sky_horizon=(0.95, 0.6, 0.35),
        noise_sigma=2.5,
        exposure=1.1,
    ),
    "night": Lighting(
        sun_elevation_deg=-30.0,
        sun_azimuth_deg=0.0,
        sun_color=(0.0, 0.0, 0.0),
        ambient=(0.025, 0.03, 0.05),
        sky_zenith=(0.005, 0.008, 0.02),
        sky_horizon=(0.03, 0.03, 0.05),
        shadows=False,
        lamps_on=True,
        lit_windows=0.35,
        noise_sigma=5.0,
        exposure=0.75,
    ),
    "fog": Lighting(
        sun_elevation_deg=40.0,
        sun_azimuth_deg=60.0,
        sun_color=(0.15, 0.15, 0.15),
        ambient=(0.55, 0.56, 0.58),
        sky_zenith=(0.72, 0.73, 0.75),
        sky_horizon=(0.72, 0.73, 0.75),
        shadows=False,
        fog_distance=22.0,
        fog_color=(0.72, 0.73, 0.75),
        noise_sigma=2.0,
    ),
}


@dataclass(frozen=True)
class CameraConfig:
    """The pinhole cameras on the vehicle (all cameras share intrinsics)."""

    width: int = 320
    height: int = 240
    hfov_deg: float = 90.0
    mount_height: float = 1.6  # metres above the road, forward and left cameras
    down_altitude: float = 40.0  # metres above the road, the aerial camera

    def intrinsics(self) -> tuple[float, float, float, float]:
        """(fx, fy, cx, cy) in OpenCV's convention: pixel (col, row) has its centre at (col, row), so the
        principal point of a centred lens is ((W - 1) / 2, (H - 1) / 2)."""
        fx = (self.width / 2) / math.tan(math.radians(self.hfov_deg) / 2)
        return (fx, fx, (self.width - 1) / 2, (self.height - 1) / 2)


@dataclass(frozen=True)
class DepthSensor:
    """A depth sensor as a robot has one: limited range, noise growing with distance, holes.

    Noise is Gaussian with ``sigma = noise_floor + noise_k * z**2`` (the quadratic growth of stereo and
    structured-light sensors). Holes: each pixel drops out with a probability growing with distance and
    with the grazing angle of the surface, in blobs of ``hole_block`` pixels; glass gives no reading.
    """

    max_range: float = 50.0
    noise_floor: float = 0.002
    noise_k: float = 5e-4
    dropout: float = 0.01
    dropout_far: float = 0.15  # extra dropout probability at max_range (quadratic in z / max_range)
    dropout_grazing: float = 0.2  # extra dropout probability for surfaces seen edge-on
    hole_block: int = 6


@dataclass(frozen=True)
class WorldConfig:
    """The street grid and what stands along it."""

    block: float = 64.0  # distance between street centre lines, metres
    road_width: float = 11.0
    sidewalk_width: float = 3.5
    kerb_height: float = 0.15
    lane_offset: float = 2.2  # the vehicle drives this far right of the centre line
    corner_radius: float = 9.0
    building_height: tuple[float, float] = (6.0, 30.0)
    building_frontage: tuple[float, float] = (8.0, 24.0)
    park_fraction: float = 0.18  # block sides that are parks (hedges, trees, benches) not buildings
    parking_occupancy: float = 0.5  # chance a kerbside parking slot holds a car, per traversal
    pedestrians_per_100m: float = 6.0
    street_trees: float = 0.45  # chance of a tree on a sidewalk slot (every 9 m)
    lamp_spacing: float = 24.0  # metres between street lamps along a kerb
    brick_fraction: float = 0.5  # buildings with a brick facade (the others plain)
    facade_tint: tuple[float, float, float] = (1.0, 1.0, 1.0)  # multiplies every facade colour
    tree_scale: float = 1.0  # multiplies every tree's canopy radius


@dataclass(frozen=True)
class Variety:
    """Ranges from which each seed draws its own street world (``SimConfig.variety``), so that worlds of
    different seeds differ in layout and style as cities do, not only in where things stand.

    Each field is the ``(low, high)`` of a uniform draw of the ``WorldConfig`` field of the same name,
    except ``building_low``/``building_high`` (the ends of ``building_height``: low-rise to high-rise
    districts), ``frontage_low``/``frontage_high`` (of ``building_frontage``) and ``facade_tint`` (one
    factor per colour channel). ``lane_offset`` follows the road width (a fifth of it: 2.2 m on the
    default 11 m road). The default ranges keep every preset's lanes on the road and its buildings under
    30 m (the ``airsim`` camera flies at 40 m).
    """

    block: tuple[float, float] = (50.0, 80.0)
    road_width: tuple[float, float] = (8.5, 14.0)
    sidewalk_width: tuple[float, float] = (2.5, 5.0)
    building_low: tuple[float, float] = (4.0, 10.0)
    building_high: tuple[float, float] = (12.0, 30.0)
    frontage_low: tuple[float, float] = (5.0, 10.0)
    frontage_high: tuple[float, float] = (14.0, 30.0)
    park_fraction: tuple[float, float] = (0.05, 0.4)
    parking_occupancy: tuple[float, float] = (0.15, 0.85)
    pedestrians_per_100m: tuple[float, float] = (1.0, 12.0)
    street_trees: tuple[float, float] = (0.1, 0.8)
    lamp_spacing: tuple[float, float] = (16.0, 36.0)
    brick_fraction: tuple[float, float] = (0.0, 1.0)
    facade_tint: tuple[float, float] = (0.75, 1.25)
    tree_scale: tuple[float, float] = (0.7, 1.3)

    def __post_init__(self) -> None:
        for name, (lo, hi) in asdict(self).items():
            if not (math.isfinite(lo) and math.isfinite(hi) and lo <= hi):
                raise ValueError(f"variety {name} must be a (low, high) range with low <= high, got ({lo}, {hi})")

    def draw(self, seed: int, base: WorldConfig) -> WorldConfig:
        """The world of ``seed``: ``base`` with every field this varies drawn from its range (the draw
        depends on the seed and the ranges only, never on ``base``'s values of those fields)."""
        rng = np.random.default_rng([seed, 9])

        def u(r: tuple[float, float]) -> float:
            return float(rng.uniform(*r))

        road = u(self.road_width)
        return replace(
            base,
            block=u(self.block),
            road_width=road,
            lane_offset=road / 5,
            sidewalk_width=u(self.sidewalk_width),
            building_height=(u(self.building_low), u(self.building_high)),
            building_frontage=(u(self.frontage_low), u(self.frontage_high)),
            park_fraction=u(self.park_fraction),
            parking_occupancy=u(self.parking_occupancy),
            pedestrians_per_100m=u(self.pedestrians_per_100m),
            street_trees=u(self.street_trees),
            lamp_spacing=u(self.lamp_spacing),
            brick_fraction=u(self.brick_fraction),
            facade_tint=(u(self.facade_tint), u(self.facade_tint), u(self.facade_tint)),
            tree_scale=u(self.tree_scale),
        )


@dataclass(frozen=True)
class SimConfig:
    """Everything that determines a dataset."""

    preset: str = "custom"
    seed: int = 0
    num_places: int = 4
    place_spacing: float = 10.0  # metres of route per place (paper: 10 m AirSim, 20 m SYNTHIA)
    frame_step: float = 2.5  # metres of route between consecutive frames
    conditions: tuple[str, ...] = ("day", "night")
    seasons: tuple[str, ...] = ("summer", "autumn")  # one per traversal (cycled if shorter)
    cameras: tuple[str, ...] = ("forward", "left")
    # Metres to the left of the vehicle's own lane that each traversal drives (cycled like ``seasons``):
    # 0 is the own lane, 3.0 the next lane towards the centre line (a revisit in another lane).
    lanes: tuple[float, ...] = (0.0,)
    labels: bool = True  # write label images; False: an RGB-D-only dataset, as a robot records one
    #: None: every seed builds ``world``; a ``Variety``: ``world`` becomes this seed's draw from its ranges
    #: (done on construction, so ``world`` and the written ``dataset.json`` hold the world actually built)
    variety: Variety | None = None
    camera: CameraConfig = field(default_factory=CameraConfig)
    depth: DepthSensor = field(default_factory=DepthSensor)
    world: WorldConfig = field(default_factory=WorldConfig)

    def __post_init__(self) -> None:
        if self.variety is not None:
            object.__setattr__(self, "world", self.variety.draw(self.seed, self.world))
        self._check_traversals()
        self._check_lanes()
        self._check_sizes()

    def _check_traversals(self) -> None:
        _check_names("condition", self.conditions, CONDITIONS)
        _check_names("season", self.seasons, SEASONS)
        for cam in self.cameras:
            camera_yaw_deg(cam)
        if len(set(self.cameras)) != len(self.cameras):
            raise ValueError(f"cameras repeat: {', '.join(self.cameras)}")
        for what, values in (
            ("condition (traversal)", self.conditions),
            ("camera", self.cameras),
            ("season", self.seasons),
        ):
            if not values:
                raise ValueError(f"at least one {what} is needed")
        if not self.lanes:
            raise ValueError("at least one lane is needed (0.0: the vehicle's own lane)")

    def _check_lanes(self) -> None:
        w = self.world
        margin = 1.0  # the vehicle's centre stays this far inside the road's edge
        lo, hi = w.lane_offset - (w.road_width / 2 - margin), w.lane_offset + (w.road_width / 2 - margin)
        for lane in self.lanes:
            if not (math.isfinite(lane) and lo <= lane <= hi):
                raise ValueError(
                    f"lane {lane} m would leave the road: lanes are metres to the left of the own lane, "
                    f"from {lo:g} to {hi:g} for a {w.road_width:g} m road driven {w.lane_offset:g} m right of "
                    "its centre"
                )

    def _check_sizes(self) -> None:
        if self.num_places < 1:
            raise ValueError(f"num_places must be at least 1, got {self.num_places}")
        if not (self.place_spacing > 0 and self.frame_step > 0):
            raise ValueError("place_spacing and frame_step must be positive metres")
        if self.frame_step > self.place_spacing:
            raise ValueError(
                f"frame_step {self.frame_step} m exceeds place_spacing {self.place_spacing} m: "
                "some places would get no frame"
            )
        if self.camera.width < 8 or self.camera.height < 8:
            raise ValueError(f"image size {self.camera.width}x{self.camera.height} is too small (8x8 at least)")

    @property
    def route_length(self) -> float:
        return self.num_places * self.place_spacing

    @property
    def frames_per_traversal(self) -> int:
        return round(self.route_length / self.frame_step)

    @property
    def num_frames(self) -> int:
        return self.frames_per_traversal * len(self.conditions) * len(self.cameras)

    def traversals(self) -> list[Traversal]:
        """One traversal per condition, in order; seasons cycle through ``seasons``."""
        return [
            Traversal(
                index=i,
                condition=c,
                season=self.seasons[i % len(self.seasons)],
                lane=float(self.lanes[i % len(self.lanes)]),
            )
            for i, c in enumerate(self.conditions)
        ]

    def to_json(self) -> dict:
        return asdict(self)


@dataclass(frozen=True)
class Traversal:
    """One drive along the route: its condition, season, lane and (through ``index``) its changes."""

    index: int
    condition: str
    season: str
    lane: float = 0.0  # metres to the left of the own lane

    @property
    def name(self) -> str:
        """``t00-dawn-spring``; a traversal in another lane ends in its shift, ``t04-dawn-spring-lane+3``."""
        base = f"t{self.index:02d}-{self.condition}-{self.season}"
        return base if self.lane == 0 else f"{base}-lane{self.lane:+g}"


def camera_yaw_deg(name: str) -> float | None:
    """How far a level camera ``name`` is turned left of the driving direction, in degrees (forward 0,
    left 90, ``yawN`` N); ``None`` for the aerial ``down`` camera. Unknown names raise ``ValueError``."""
    if name in ("forward", "left"):
        return 0.0 if name == "forward" else 90.0
    if name == "down":
        return None
    m = YAW_CAMERA.fullmatch(name)
    if m is None or not 1 <= abs(int(m.group(1))) <= 179:
        raise ValueError(
            f"unknown camera {name!r}; valid: {', '.join(CAMERAS)}, or yawN / yaw-N "
            "(the forward camera turned N degrees left / right, N from 1 to 179)"
        )
    return float(m.group(1))


def camera_key(name: str) -> int:
    """A stable number for each camera: its order in datasets and its part of the frames' noise seeds
    (forward 0, left 1, down 2, as they always were; ``yawN`` 100 + N mod 360)."""
    if name in CAMERAS:
        return CAMERAS.index(name)
    return 100 + int(camera_yaw_deg(name)) % 360


def _check_names(what: str, given: tuple[str, ...], valid: tuple[str, ...]) -> None:
    bad = [g for g in given if g not in valid]
    if bad:
        raise ValueError(f"unknown {what} {', '.join(map(repr, bad))}; valid: {', '.join(valid)}")


PRESETS: dict[str, SimConfig] = {
    # Seconds, for tests: 4 places, 2 traversals (day, night), forward + left.
    "tiny": SimConfig(preset="tiny", num_places=4, frame_step=5.0),
    # A few thousand frames: 40 places x 10 frames x 4 conditions x 2 cameras = 3,200.
    "small": SimConfig(
        preset="small",
        num_places=40,
        frame_step=1.0,
        conditions=("dawn", "day", "night", "fog"),
        seasons=("spring", "summer", "autumn", "winter"),
    ),
    # Revisits as robots make them (for evaluation): small's 40 places driven dawn, day, night, fog, dawn
    # again in the own lane and dawn in the next lane (3 m to the left), each with the forward and left
    # cameras and the forward camera turned 30 degrees either way: 6 x 400 x 4 = 9,600 frames.
    "revisits": SimConfig(
        preset="revisits",
        num_places=40,
        frame_step=1.0,
        conditions=("dawn", "day", "night", "fog", "dawn", "dawn"),
        seasons=("spring", "summer", "autumn", "winter", "spring", "spring"),
        lanes=(0.0, 0.0, 0.0, 0.0, 0.0, 3.0),
        cameras=("forward", "left", "yaw30", "yaw-30"),
    ),
    # Like the paper's Table 1: 100 places, 10,000 frames (1,250 per traversal and camera). The
    # traversals mirror its SYNTHIA choice (Dawn, Summer, Night, Fog).
    "paper": SimConfig(
        preset="paper",
        num_places=100,
        frame_step=0.8,
        conditions=("dawn", "day", "night", "fog"),
        seasons=("spring", "summer", "autumn", "winter"),
    ),
    # The paper's AirSim setting (its section 4.1.1, Table 1): a forward camera on a car and a downward
    # camera on a UAV flying the same route straight above it, so a route position has one place label
    # for both views ("ignoring the offset in z"). One condition, day: the AirSim dataset has a single
    # daylight appearance (the paper varies appearance only on SYNTHIA), summer foliage. 100 places of
    # 10 m, 50 frames per place and view (frame_step 0.2 m): 5,000 frames a view, 10,000 in all.
    # Altitude 40 m: the paper gives no figure. The UAV must fly clear of the roofs (buildings are at
    # most 30 m tall, 30.55 m with kerb and cornice: 40 m leaves 9.5 m) and see the street within the
    # 50 m depth range (the road lies 40 m below, its noise sigma 0.8 m, so 50 m is 12 sigma away). The
    # 90-degree lens then sees 80 m across the route and 60 m along it, so a place's 10 m stays in view
    # in each of its frames. Pinned here, not inherited, so a change of the default leaves it.
    # Labels: the downward view sees no sky; it sees road, terrain, building, vegetation, car, hedge,
    # wall, fence, bench and traffic_sign, all classes the AirSim reader's mapping of X-View's table
    # (AIRSIM_TO_OURS) produces, and also sidewalk (about 11% of its pixels), lane_marking (1%), pole,
    # pedestrian and traffic_light (under 0.5% together), which that mapping never produces: X-View's
    # table has no such classes. The forward view sees these too (and sky). Every label is one of our
    # class table's; fold those five (into road or void, say) to match the real AirSim's class set.
    "airsim": SimConfig(
        preset="airsim",
        num_places=100,
        frame_step=0.2,
        conditions=("day",),
        seasons=("summer",),
        cameras=("forward", "down"),
        camera=CameraConfig(down_altitude=40.0),
    ),
}


def preset(name: str, **overrides: object) -> SimConfig:
    """A named preset, with fields replaced by ``overrides`` (for example ``seed=1``)."""
    if name not in PRESETS:
        raise ValueError(f"unknown preset {name!r}; valid: {', '.join(PRESETS)}")
    return replace(PRESETS[name], **overrides)

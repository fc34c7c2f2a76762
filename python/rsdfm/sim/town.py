"""Procedural town blocks around an intersection or along a roadside (world frame, metres, z up).

A :class:`Town` holds the static scene: the road layout (which arms exist, lanes per direction, sidewalk
width), the static box meshes (buildings with rooftop structures, trees as trunk + two crossed crown boxes)
and the ground raster the renderer samples (asphalt, lane markings, stop lines, zebra crossings,
sidewalks with curbs and tiles, grass and plazas), with the static shadows baked in a separate mask.

Right-hand traffic: on the east–west road, eastbound lanes lie at y < 0; on the north–south road,
northbound lanes lie at x > 0. The intersection is centred on the world origin.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from PIL import Image, ImageDraw

from rsdfm.geometry import box_corners_xy

LANE_WIDTH = 3.5
CROSSWALK_WIDTH = 3.0
# The ground raster covers [-RASTER_HALF_EXTENT, RASTER_HALF_EXTENT]² at RASTER_RESOLUTION (m / texel).
RASTER_HALF_EXTENT = 128.0
RASTER_RESOLUTION = 0.1
# Roads reach this far from the centre; agents spawn and leave there, out of every UAV's view.
ROAD_HALF_LENGTH = 118.0

LAYOUTS = ("cross", "tee", "straight")


@dataclass
class BoxMeshes:
    """Oriented boxes standing on (or above) the ground, the renderer's only primitive.

    Every array has a leading box dimension B: ``centre_xy`` [B, 2], ``z_range`` [B, 2] (bottom, top),
    ``size_lw`` [B, 2] (length along ``yaw``, width), ``yaw`` [B], ``top_colour`` and ``side_colour``
    [B, 3] in [0, 1], ``object_id`` [B] (0 for static scenery, the agent's id ≥ 1 otherwise),
    ``windowed`` [B] bool (walls drawn with rows of windows: buildings).
    """

    centre_xy: np.ndarray
    z_range: np.ndarray
    size_lw: np.ndarray
    yaw: np.ndarray
    top_colour: np.ndarray
    side_colour: np.ndarray
    object_id: np.ndarray
    windowed: np.ndarray

    @classmethod
    def empty(cls) -> BoxMeshes:
        return cls(
            np.zeros((0, 2)),
            np.zeros((0, 2)),
            np.zeros((0, 2)),
            np.zeros(0),
            np.zeros((0, 3)),
            np.zeros((0, 3)),
            np.zeros(0, dtype=np.int64),
            np.zeros(0, dtype=bool),
        )

    @classmethod
    def concatenate(cls, parts: list[BoxMeshes]) -> BoxMeshes:
        return cls(*(np.concatenate([getattr(p, f) for p in parts]) for f in cls.__dataclass_fields__))

    def __len__(self) -> int:
        return len(self.yaw)

    def corners(self) -> np.ndarray:
        """``[B, 8, 3]`` world corners: bottom face 0–3 then top face 4–7, counter-clockwise from above
        (the order of :func:`rsdfm.geometry.box_corners_xy`)."""
        xy = box_corners_xy(self.centre_xy, self.size_lw[:, 0], self.size_lw[:, 1], self.yaw)  # [B, 4, 2]
        bottom = np.concatenate([xy, np.repeat(self.z_range[:, None, :1], 4, axis=1)], axis=-1)
        top = np.concatenate([xy, np.repeat(self.z_range[:, None, 1:], 4, axis=1)], axis=-1)
        return np.concatenate([bottom, top], axis=1)


@dataclass
class Town:
    """The static part of one scene."""

    layout: str
    lanes_ew: int  # lanes per direction on the east–west road
    lanes_ns: int  # lanes per direction on the north–south road (0 for a straight roadside)
    sidewalk: float
    static_meshes: BoxMeshes
    ground: np.ndarray  # [R, R, 3] uint8, row ↔ y, column ↔ x, texel (0, 0) at (−R/2, −R/2)·resolution
    static_shadow: np.ndarray  # [R, R] uint8, 255 = lit
    sun_direction: np.ndarray  # unit vector towards the sun (z > 0)

    @property
    def half_ew(self) -> float:
        """Half width of the east–west carriageway."""
        return self.lanes_ew * LANE_WIDTH

    @property
    def half_ns(self) -> float:
        """Half width of the north–south carriageway (0 when there is none)."""
        return self.lanes_ns * LANE_WIDTH

    @property
    def has_junction(self) -> bool:
        return self.lanes_ns > 0


def stop_line_distance(cross_half: float) -> float:
    """Distance from the junction centre to the stop line of a road crossing one of half width
    ``cross_half``: past the zebra (which starts at the crossing road's edge) and a 2 m gap."""
    return cross_half + CROSSWALK_WIDTH + 2.0


def _smooth_noise(rng: np.random.Generator, size: int, cells: int) -> np.ndarray:
    """``[size, size]`` float32 noise in about [-1, 1] with features of ``size / cells`` texels."""
    small = rng.standard_normal((cells, cells)).astype(np.float32)
    image = Image.fromarray(small, mode="F").resize((size, size), Image.Resampling.BICUBIC)
    return np.clip(np.asarray(image) / 2.0, -1.5, 1.5)


class _RasterCanvas:
    """PIL drawing in world coordinates on the ground raster (row ↔ y, column ↔ x)."""

    def __init__(self, image: Image.Image) -> None:
        self.image = image
        self.draw = ImageDraw.Draw(image)

    @staticmethod
    def to_px(x: float, y: float) -> tuple[float, float]:
        return (x + RASTER_HALF_EXTENT) / RASTER_RESOLUTION, (y + RASTER_HALF_EXTENT) / RASTER_RESOLUTION

    def rect(self, x0: float, y0: float, x1: float, y1: float, fill: int) -> None:
        (a, b), (c, d) = self.to_px(min(x0, x1), min(y0, y1)), self.to_px(max(x0, x1), max(y0, y1))
        self.draw.rectangle([a, b, c, d], fill=fill)

    def polygon(self, points_xy: np.ndarray, fill: int) -> None:
        self.draw.polygon([self.to_px(float(x), float(y)) for x, y in points_xy], fill=fill)


def _road_rectangles(
    town_layout: str, half_ew: float, half_ns: float
) -> list[tuple[float, float, float, float]]:
    """Carriageway rectangles ``(x0, y0, x1, y1)``."""
    rects = [(-ROAD_HALF_LENGTH, -half_ew, ROAD_HALF_LENGTH, half_ew)]
    if town_layout == "cross":
        rects.append((-half_ns, -ROAD_HALF_LENGTH, half_ns, ROAD_HALF_LENGTH))
    elif town_layout == "tee":
        rects.append((-half_ns, 0.0, half_ns, ROAD_HALF_LENGTH))
    return rects


def _paint_ground(
    rng: np.random.Generator,
    layout: str,
    half_ew: float,
    half_ns: float,
    sidewalk: float,
    lanes_ew: int,
    lanes_ns: int,
) -> np.ndarray:
    """The ground colour raster ``[R, R, 3]`` uint8."""
    size = round(2 * RASTER_HALF_EXTENT / RASTER_RESOLUTION)
    # Material map: 0 grass, 1 plaza/concrete, 2 sidewalk, 3 curb, 4 asphalt, 5 white paint, 6 yellow paint.
    material = Image.new("L", (size, size), 0)
    canvas = _RasterCanvas(material)
    # Plazas and parking lots on some blocks give the ground variety.
    for _ in range(rng.integers(2, 6)):
        cx, cy = rng.uniform(-100, 100, size=2)
        w, h = rng.uniform(10, 35, size=2)
        canvas.rect(cx - w / 2, cy - h / 2, cx + w / 2, cy + h / 2, 1)
    roads = _road_rectangles(layout, half_ew, half_ns)
    for x0, y0, x1, y1 in roads:  # sidewalks (with curbs) first, carriageways on top
        pad = sidewalk
        canvas.rect(x0 - (pad if x0 > -ROAD_HALF_LENGTH else 0), y0 - pad, x1 + pad, y1 + pad, 2)
    for x0, y0, x1, y1 in roads:
        canvas.rect(x0 - 0.25 * (x0 > -ROAD_HALF_LENGTH), y0 - 0.25, x1 + 0.25, y1 + 0.25, 3)
    for x0, y0, x1, y1 in roads:
        canvas.rect(x0, y0, x1, y1, 4)
    junction = layout != "straight"
    stop_ew = stop_line_distance(half_ns)  # stop lines on the east–west road
    stop_ns = stop_line_distance(half_ew)

    def dashed(axis_x: bool, offset: float, start: float, end: float, colour: int) -> None:
        for a in np.arange(start, end, 9.0):
            b = min(a + 3.0, end)
            if axis_x:
                canvas.rect(a, offset - 0.075, b, offset + 0.075, colour)
            else:
                canvas.rect(offset - 0.075, a, offset + 0.075, b, colour)

    def road_marks(axis_x: bool, lanes: int, half: float, stop: float, arms: tuple[bool, bool]) -> None:
        # Segments of the road outside the junction: (start, end) along its axis.
        segments = []
        if not junction:
            segments = [(-ROAD_HALF_LENGTH, ROAD_HALF_LENGTH)]
        else:
            if arms[0]:
                segments.append((-ROAD_HALF_LENGTH, -stop + 0.4))
            if arms[1]:
                segments.append((stop - 0.4, ROAD_HALF_LENGTH))
        for a, b in segments:
            for sign in (-1, 1):  # double yellow centre line
                if axis_x:
                    canvas.rect(a, sign * 0.2 - 0.075, b, sign * 0.2 + 0.075, 6)
                else:
                    canvas.rect(sign * 0.2 - 0.075, a, sign * 0.2 + 0.075, b, 6)
            for k in range(1, lanes):
                for sign in (-1, 1):
                    dashed(axis_x, sign * k * LANE_WIDTH, a, b, 5)
            for sign in (-1, 1):  # edge lines
                if axis_x:
                    canvas.rect(a, sign * (half - 0.3) - 0.075, b, sign * (half - 0.3) + 0.075, 5)
                else:
                    canvas.rect(sign * (half - 0.3) - 0.075, a, sign * (half - 0.3) + 0.075, b, 5)
        if not junction:
            return
        for end, exists in zip((-1, 1), arms, strict=True):
            if not exists:
                continue
            # Stop line across the incoming half (right-hand traffic) and a zebra over the whole road.
            s = end * stop
            incoming = (-half, 0.0) if (end < 0) == axis_x else (0.0, half)
            zebra_mid = end * (stop - 2.0 - CROSSWALK_WIDTH / 2)
            if axis_x:
                canvas.rect(s - 0.25, incoming[0], s + 0.25, incoming[1], 5)
                for y in np.arange(-half + 0.3, half - 0.3, 1.0):
                    canvas.rect(
                        zebra_mid - CROSSWALK_WIDTH / 2, y, zebra_mid + CROSSWALK_WIDTH / 2, y + 0.5, 5
                    )
            else:
                canvas.rect(incoming[0], s - 0.25, incoming[1], s + 0.25, 5)
                for x in np.arange(-half + 0.3, half - 0.3, 1.0):
                    canvas.rect(
                        x, zebra_mid - CROSSWALK_WIDTH / 2, x + 0.5, zebra_mid + CROSSWALK_WIDTH / 2, 5
                    )

    road_marks(True, lanes_ew, half_ew, stop_ew, (True, True))
    if layout != "straight":
        road_marks(False, lanes_ns, half_ns, stop_ns, (layout == "cross", True))
    mat = np.asarray(material)

    def shade_between(low: list[float], high: list[float]) -> np.ndarray:
        # One scalar blend keeps the material's hue (per-channel draws would tint sidewalks pink).
        return (
            np.array(low) + rng.uniform() * (np.array(high) - np.array(low)) + rng.uniform(-0.015, 0.015, 3)
        )

    palette = np.array(
        [
            shade_between([0.22, 0.36, 0.14], [0.36, 0.48, 0.20]),  # grass
            shade_between([0.55, 0.53, 0.50], [0.70, 0.68, 0.64]),  # plaza
            shade_between([0.62, 0.61, 0.59], [0.76, 0.75, 0.72]),  # sidewalk
            [0.80, 0.80, 0.78],  # curb
            shade_between([0.20, 0.20, 0.21], [0.32, 0.32, 0.33]),  # asphalt
            [0.88, 0.88, 0.86],  # white paint
            [0.86, 0.72, 0.22],  # yellow paint
        ],
        dtype=np.float32,
    )
    colour = palette[mat]
    # Texture: coarse patches (dry grass, worn asphalt) plus fine grain.
    coarse = _smooth_noise(rng, size, 48)[..., None]
    fine = _smooth_noise(rng, size, 640)[..., None]
    amplitude = np.array([0.16, 0.05, 0.04, 0.02, 0.06, 0.03, 0.03], dtype=np.float32)[mat][..., None]
    colour *= 1.0 + amplitude * (0.8 * coarse + 0.6 * fine)
    grass = (mat == 0)[..., None]
    colour += grass * coarse * np.array([0.03, 0.02, -0.02], dtype=np.float32)
    # Sidewalk tiles: thin darker joints every 1.5 m.
    coords = (np.arange(size) + 0.5) * RASTER_RESOLUTION - RASTER_HALF_EXTENT
    joint = (np.abs((coords % 1.5) - 0.75) > 0.70).astype(np.float32)
    tiles = np.maximum(joint[None, :], joint[:, None])
    colour[mat == 2] *= (1.0 - 0.12 * tiles[mat == 2])[:, None]
    return (np.clip(colour, 0, 1) * 255).astype(np.uint8)


def convex_hull(points: np.ndarray) -> np.ndarray:
    """Counter-clockwise convex hull of ``[P, 2]`` points (Andrew's monotone chain)."""
    pts = sorted(map(tuple, points))

    def cross(o: tuple[float, ...], a: tuple[float, ...], b: tuple[float, ...]) -> float:
        return (a[0] - o[0]) * (b[1] - o[1]) - (a[1] - o[1]) * (b[0] - o[0])

    lower: list = []
    for p in pts:
        while len(lower) >= 2 and cross(lower[-2], lower[-1], p) <= 0:
            lower.pop()
        lower.append(p)
    upper: list = []
    for p in reversed(pts):
        while len(upper) >= 2 and cross(upper[-2], upper[-1], p) <= 0:
            upper.pop()
        upper.append(p)
    return np.array(lower[:-1] + upper[:-1])


def shadow_polygons(meshes: BoxMeshes, sun_direction: np.ndarray) -> list[np.ndarray]:
    """Ground shadow outline ``[P, 2]`` of every box for a sun in ``sun_direction`` (towards the sun)."""
    corners = meshes.corners()
    shift = sun_direction[:2] / sun_direction[2]
    ground = corners[..., :2] - corners[..., 2:3] * shift
    return [convex_hull(g) for g in ground]


def draw_shadows(mask: Image.Image, meshes: BoxMeshes, sun_direction: np.ndarray, darkness: int) -> None:
    """Darken ``mask`` (mode "L", 255 = lit) under the shadows of ``meshes``."""
    canvas = _RasterCanvas(mask)
    for polygon in shadow_polygons(meshes, sun_direction):
        canvas.polygon(polygon, darkness)


WALL_PALETTE = np.array(
    [
        [0.78, 0.74, 0.66],
        [0.62, 0.60, 0.58],
        [0.62, 0.36, 0.30],
        [0.86, 0.85, 0.82],
        [0.45, 0.55, 0.64],
        [0.70, 0.62, 0.48],
        [0.52, 0.50, 0.46],
    ]
)


def _building_lots(rng: np.random.Generator, town: Town) -> list[tuple[float, float, float, float]]:
    """Footprints ``(x0, x1, y0, y1)``: a row fronting every road just past its sidewalk (the buildings
    that occlude the street), then a jittered lattice filling the blocks behind."""
    reach = 105.0
    lots: list[tuple[float, float, float, float]] = []

    def free(x0: float, x1: float, y0: float, y1: float, margin: float) -> bool:
        if _overlaps_roads(town, x0, x1, y0, y1, margin):
            return False
        return not any(
            x0 < b1 + 1.5 and x1 > b0 - 1.5 and y0 < c1 + 1.5 and y1 > c0 - 1.5 for b0, b1, c0, c1 in lots
        )

    setback = town.sidewalk + float(rng.uniform(0.8, 3.0))
    roads = [(True, town.half_ew)] + ([(False, town.half_ns)] if town.has_junction else [])
    for along_x, half in roads:
        for side in (-1.0, 1.0):
            position = -reach + rng.uniform(0, 6)
            while position < reach:
                frontage, depth = rng.uniform(8, 22), rng.uniform(8, 18)
                near, far = side * (half + setback), side * (half + setback + depth)
                a, b = position, position + frontage
                lot = (
                    (a, b, min(near, far), max(near, far))
                    if along_x
                    else (min(near, far), max(near, far), a, b)
                )
                if rng.random() < 0.8 and free(*lot, margin=setback - 0.1):
                    lots.append(lot)
                position = b + rng.uniform(1.5, 7)
    for gx in np.arange(-reach, reach, 18.0):
        for gy in np.arange(-reach, reach, 18.0):
            if rng.random() < 0.15:  # gaps: yards, parks
                continue
            length, width = rng.uniform(8, 17, size=2)
            cx, cy = gx + 9 + rng.uniform(-2, 2), gy + 9 + rng.uniform(-2, 2)
            lot = (cx - length / 2, cx + length / 2, cy - width / 2, cy + width / 2)
            if free(*lot, margin=setback):
                lots.append(lot)
    return lots


def _building_meshes(rng: np.random.Generator, town: Town, keep_clear: np.ndarray) -> BoxMeshes:
    """Buildings with rooftop structures on the lots of :func:`_building_lots`; none within 6 m of a point
    of ``keep_clear`` [N, 2] (the UAVs' ground points) and none taller than 18 m within 15 m of one."""
    rows: list[list[float]] = []
    for x0, x1, y0, y1 in _building_lots(rng, town):
        cx, cy, length, width = (x0 + x1) / 2, (y0 + y1) / 2, x1 - x0, y1 - y0
        gap = np.hypot(
            np.maximum(np.abs(keep_clear[:, 0] - cx) - length / 2, 0),
            np.maximum(np.abs(keep_clear[:, 1] - cy) - width / 2, 0),
        )
        if gap.size and gap.min() < 6.0:
            continue
        cap = 18.0 if gap.size and gap.min() < 15.0 else 26.0
        height = float(np.clip(rng.lognormal(math.log(11), 0.5), 4, cap))
        wall = np.clip(WALL_PALETTE[rng.integers(len(WALL_PALETTE))] * rng.uniform(0.85, 1.1), 0, 1)
        roof = np.clip(rng.uniform(0.30, 0.55) * np.ones(3) + rng.uniform(-0.04, 0.04, 3), 0, 1)
        rows.append([cx, cy, 0.0, height, length, width, 0.0, *roof, *wall, 1.0])
        if rng.random() < 0.6:  # stairwell / AC unit on the roof
            sl, sw = rng.uniform(2, 4, size=2)
            ox = rng.uniform(-(length - sl) / 2, (length - sl) / 2)
            oy = rng.uniform(-(width - sw) / 2, (width - sw) / 2)
            top = height + rng.uniform(1.2, 3.0)
            rows.append([cx + ox, cy + oy, height, top, sl, sw, 0.0, *(roof * 0.85), *(wall * 0.9), 0.0])
    return _meshes_from_rows(rows)


def _overlaps_roads(town: Town, x0: float, x1: float, y0: float, y1: float, margin: float) -> bool:
    for rx0, ry0, rx1, ry1 in _road_rectangles(town.layout, town.half_ew, town.half_ns):
        if x0 < rx1 + margin and x1 > rx0 - margin and y0 < ry1 + margin and y1 > ry0 - margin:
            return True
    return False


def _tree_meshes(rng: np.random.Generator, town: Town, buildings: BoxMeshes) -> BoxMeshes:
    """Street trees along the sidewalks plus trees in yards: trunk + two crown boxes at 45°."""
    positions = []
    offset_ew = town.half_ew + town.sidewalk - 0.8
    spacing = rng.uniform(8, 14)
    for side in (-1, 1):
        for x in np.arange(-ROAD_HALF_LENGTH + rng.uniform(0, spacing), ROAD_HALF_LENGTH, spacing):
            if town.has_junction and abs(x) < town.half_ns + town.sidewalk + 4:
                continue
            if rng.random() < 0.75:
                positions.append((x, side * offset_ew))
    if town.has_junction:
        offset_ns = town.half_ns + town.sidewalk - 0.8
        for side in (-1, 1):
            for y in np.arange(-ROAD_HALF_LENGTH + rng.uniform(0, spacing), ROAD_HALF_LENGTH, spacing):
                if abs(y) < town.half_ew + town.sidewalk + 4 or (town.layout == "tee" and y < 0):
                    continue
                if rng.random() < 0.75:
                    positions.append((side * offset_ns, y))
    for _ in range(rng.integers(15, 40)):  # yards
        x, y = rng.uniform(-105, 105, size=2)
        if not _overlaps_roads(town, x - 3, x + 3, y - 3, y + 3, town.sidewalk + 1):
            positions.append((x, y))
    rows = []
    corners = buildings.corners()[:, :4, :2] if len(buildings) else np.zeros((0, 4, 2))
    for x, y in positions:
        if len(corners) and np.any(
            (corners[:, :, 0].min(1) - 2 < x)
            & (corners[:, :, 0].max(1) + 2 > x)
            & (corners[:, :, 1].min(1) - 2 < y)
            & (corners[:, :, 1].max(1) + 2 > y)
        ):
            continue
        trunk_h = rng.uniform(1.8, 3.5)
        crown = rng.uniform(2.8, 6.0)
        crown_h = rng.uniform(2.5, 5.5)
        green = np.clip(
            np.array([0.16, 0.34, 0.12]) * rng.uniform(0.7, 1.3) + rng.uniform(-0.04, 0.04, 3), 0, 1
        )
        bark = np.array([0.36, 0.26, 0.18]) * rng.uniform(0.8, 1.2)
        yaw = rng.uniform(0, math.pi / 2)
        rows.append([x, y, 0.0, trunk_h + 0.3, 0.35, 0.35, yaw, *bark, *bark, 0.0])
        rows.append([x, y, trunk_h, trunk_h + crown_h, crown, crown, yaw, *(green * 1.15), *green, 0.0])
        rows.append(
            [
                x,
                y,
                trunk_h + 0.4,
                trunk_h + crown_h * 0.85,
                crown * 1.05,
                crown * 1.05,
                yaw + math.pi / 4,
                *(green * 1.05),
                *(green * 0.92),
                0.0,
            ]
        )
    return _meshes_from_rows(rows)


def _meshes_from_rows(rows: list[list[float]]) -> BoxMeshes:
    """Rows of ``cx, cy, z0, z1, length, width, yaw, top rgb, side rgb, windowed`` (static scenery)."""
    if not rows:
        return BoxMeshes.empty()
    a = np.asarray(rows, dtype=np.float64)
    return BoxMeshes(
        a[:, 0:2],
        a[:, 2:4],
        a[:, 4:6],
        a[:, 6],
        a[:, 7:10],
        a[:, 10:13],
        np.zeros(len(a), np.int64),
        a[:, 13] > 0,
    )


def build_town(rng: np.random.Generator, uav_ground_xy: np.ndarray) -> Town:
    """A random town; no building stands within 6 m of a UAV's ground point ``uav_ground_xy`` [N, 2]."""
    layout = str(rng.choice(LAYOUTS, p=[0.6, 0.25, 0.15]))
    lanes_ew = int(rng.integers(1, 3))
    lanes_ns = int(rng.integers(1, 3)) if layout != "straight" else 0
    sidewalk = float(rng.uniform(2.5, 4.5))
    elevation = math.radians(rng.uniform(35, 70))
    azimuth = rng.uniform(-math.pi, math.pi)
    sun = np.array(
        [
            math.cos(elevation) * math.cos(azimuth),
            math.cos(elevation) * math.sin(azimuth),
            math.sin(elevation),
        ]
    )
    town = Town(
        layout=layout,
        lanes_ew=lanes_ew,
        lanes_ns=lanes_ns,
        sidewalk=sidewalk,
        static_meshes=BoxMeshes.empty(),
        ground=np.zeros((0, 0, 3), np.uint8),
        static_shadow=np.zeros((0, 0), np.uint8),
        sun_direction=sun,
    )
    buildings = _building_meshes(rng, town, uav_ground_xy)
    trees = _tree_meshes(rng, town, buildings)
    town.static_meshes = BoxMeshes.concatenate([buildings, trees])
    town.ground = _paint_ground(rng, layout, town.half_ew, town.half_ns, sidewalk, lanes_ew, lanes_ns)
    size = town.ground.shape[0]
    mask = Image.new("L", (size, size), 255)
    draw_shadows(mask, town.static_meshes, sun, SHADOW_LEVEL)
    town.static_shadow = np.asarray(mask).copy()
    return town


SHADOW_LEVEL = 120  # shadow mask value: lit × (SHADOW_LEVEL / 255) outside the sun, ambient remains

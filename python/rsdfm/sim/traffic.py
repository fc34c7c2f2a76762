"""Traffic on a :class:`~rsdfm.sim.town.Town`: vehicles, bicycles and pedestrians with plausible kinematics.

Vehicles and bicycles follow lane paths (straight on, right and left turns through the junction drawn as
cubic Bézier curves) with the Intelligent Driver Model: they keep their gap to whatever is ahead of them
(vehicles, bicycles, pedestrians on a crossing), slow down for curves and stop at the stop line while
their light is red. Pedestrians walk along the sidewalks and cross on the zebra when the traffic they cross
has red; some stand still. The simulation runs at ``SIM_DT`` and is sampled at 2 Hz keyframes.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from rsdfm.sim.town import CROSSWALK_WIDTH, LANE_WIDTH, ROAD_HALF_LENGTH, BoxMeshes, Town, stop_line_distance

SIM_DT = 0.1
KEYFRAME_DT = 0.5
WARMUP_S = 25.0

# Vehicle body types: (nuScenes category, length, width, height range, probability).
VEHICLE_TYPES = (
    ("vehicle.car", (3.9, 4.9), (1.7, 1.95), (1.4, 1.6), 0.58),
    ("vehicle.car", (4.5, 5.1), (1.85, 2.05), (1.65, 1.9), 0.17),  # SUVs
    ("vehicle.truck", (5.0, 5.8), (1.95, 2.1), (2.0, 2.5), 0.10),  # vans
    ("vehicle.truck", (6.5, 9.0), (2.3, 2.55), (2.9, 3.5), 0.09),
    ("vehicle.bus.rigid", (10.5, 12.5), (2.5, 2.6), (3.0, 3.3), 0.06),
)
CAR_COLOURS = np.array(
    [
        [0.92, 0.92, 0.92],
        [0.08, 0.08, 0.09],
        [0.55, 0.56, 0.58],
        [0.72, 0.10, 0.10],
        [0.10, 0.22, 0.55],
        [0.80, 0.75, 0.70],
        [0.15, 0.40, 0.22],
        [0.90, 0.72, 0.10],
        [0.30, 0.32, 0.36],
        [0.95, 0.45, 0.10],
    ]
)
GLASS = np.array([0.10, 0.12, 0.16])


@dataclass
class Path:
    """A polyline sampled every ~0.5 m: points [S, 2], headings [S], arc length [S], speed limit [S]."""

    points: np.ndarray
    heading: np.ndarray
    s: np.ndarray
    speed_limit: np.ndarray
    stop_s: float | None  # arc length of the stop line, None when the path has no light
    phase: int  # which light governs it (0 east–west, 1 north–south)

    @property
    def length(self) -> float:
        return float(self.s[-1])

    def pose(self, s: np.ndarray | float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(x, y, heading)`` at arc lengths ``s``."""
        x = np.interp(s, self.s, self.points[:, 0])
        y = np.interp(s, self.s, self.points[:, 1])
        # Unwrapped headings interpolate without a jump at ±π.
        h = np.interp(s, self.s, self.heading)
        return x, y, h


def _make_path(points: np.ndarray, stop_point: np.ndarray | None, phase: int, lateral_accel: float) -> Path:
    seg = np.linalg.norm(np.diff(points, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    d = np.gradient(points, axis=0)
    heading = np.unwrap(np.arctan2(d[:, 1], d[:, 0]))
    curvature = np.abs(np.gradient(heading)) / np.maximum(np.gradient(s), 1e-6)
    limit = np.sqrt(lateral_accel / np.maximum(curvature, 1e-4))
    # Braking-aware limit: v(s) ≤ sqrt(v_lim(s')² + 2 b (s' − s)) for every s' ahead.
    decel = 2.0
    ahead = limit.copy()
    for i in range(len(s) - 2, -1, -1):
        ahead[i] = min(limit[i], math.sqrt(ahead[i + 1] ** 2 + 2 * decel * (s[i + 1] - s[i])))
    stop_s = None
    if stop_point is not None:
        stop_s = float(s[np.argmin(np.linalg.norm(points - stop_point, axis=1))])
    return Path(points, heading, s, ahead, stop_s, phase)


def _bezier(p0: np.ndarray, d0: np.ndarray, p1: np.ndarray, d1: np.ndarray, n: int) -> np.ndarray:
    """Cubic Bézier from p0 leaving along d0 to p1 arriving along d1."""
    handle = 0.55 * np.linalg.norm(p1 - p0)
    c0, c1 = p0 + d0 * handle, p1 - d1 * handle
    t = np.linspace(0, 1, n)[:, None]
    return (1 - t) ** 3 * p0 + 3 * (1 - t) ** 2 * t * c0 + 3 * (1 - t) * t**2 * c1 + t**3 * p1


def _rot(angle: float) -> np.ndarray:
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[c, -s], [s, c]])


def _line(a: np.ndarray, b: np.ndarray, step: float = 0.5) -> np.ndarray:
    n = max(2, int(np.linalg.norm(b - a) / step) + 1)
    t = np.linspace(0, 1, n)[:, None]
    return a + (b - a) * t


@dataclass
class Approach:
    """One incoming direction of travel: its rotation from the canonical 'from the west heading east'."""

    angle: float  # rotation of the canonical frame
    own_lanes: int
    cross_half: float  # half width of the road crossed at the junction (0: no junction)
    phase: int
    turns: tuple[str, ...]  # movements allowed: "straight", "right", "left"


def lane_paths(
    town: Town, lateral_offset: float = 0.0, lane: str = "any"
) -> dict[tuple[int, int, str], Path]:
    """Every (approach, lane, movement) path of a town.

    ``lateral_offset`` shifts the path towards the curb (bicycles ride there); ``lane`` picks
    "any" (all lanes) or "curb" (only the rightmost lane).
    """
    approaches = []
    junction = town.has_junction
    # East–west road: from the west (heading east, angle 0) and from the east (angle π).
    ew_turns_w: tuple[str, ...] = (
        ("straight", "left", "right") if town.layout == "cross" else ("straight", "left")
    )
    ew_turns_e: tuple[str, ...] = (
        ("straight", "left", "right") if town.layout == "cross" else ("straight", "right")
    )
    if town.layout == "straight":
        ew_turns_w = ew_turns_e = ("straight",)
    approaches.append(Approach(0.0, town.lanes_ew, town.half_ns if junction else 0.0, 0, ew_turns_w))
    approaches.append(Approach(math.pi, town.lanes_ew, town.half_ns if junction else 0.0, 0, ew_turns_e))
    if town.layout == "cross":
        approaches.append(
            Approach(math.pi / 2, town.lanes_ns, town.half_ew, 1, ("straight", "left", "right"))
        )
    if junction:
        approaches.append(
            Approach(
                -math.pi / 2,
                town.lanes_ns,
                town.half_ew,
                1,
                ("straight", "left", "right") if town.layout == "cross" else ("left", "right"),
            )
        )
    paths = {}
    for a_index, approach in enumerate(approaches):
        rotation = _rot(approach.angle)
        # Lanes of the road we turn into: the crossing road's lanes (lanes of the other road).
        exit_lanes = town.lanes_ns if approach.phase == 0 else town.lanes_ew
        own_half = approach.own_lanes * LANE_WIDTH
        lanes = range(approach.own_lanes) if lane == "any" else [approach.own_lanes - 1]
        for k in lanes:
            y_lane = -(k + 0.5) * LANE_WIDTH - lateral_offset  # right-hand traffic: heading +x on y < 0
            entry_x = -(approach.cross_half + 0.5) if junction else 0.0
            stop_x = -stop_line_distance(approach.cross_half)
            start = np.array([-ROAD_HALF_LENGTH, y_lane])
            for turn in approach.turns:
                if turn == "straight":
                    pts = _line(start, np.array([ROAD_HALF_LENGTH, y_lane]))
                elif turn == "right" and k == approach.own_lanes - 1:
                    # Into the curb lane of the crossing road, heading −y (canonical south).
                    x_exit = -(exit_lanes - 0.5) * LANE_WIDTH - lateral_offset
                    p0, p1 = np.array([entry_x, y_lane]), np.array([x_exit, -(own_half + 0.5)])
                    curve = _bezier(p0, np.array([1.0, 0]), p1, np.array([0, -1.0]), 24)
                    pts = np.concatenate(
                        [_line(start, p0)[:-1], curve, _line(p1, np.array([x_exit, -ROAD_HALF_LENGTH]))[1:]]
                    )
                elif turn == "left" and k == 0:
                    x_exit = 0.5 * LANE_WIDTH
                    p0, p1 = np.array([entry_x, y_lane]), np.array([x_exit, own_half + 0.5])
                    curve = _bezier(p0, np.array([1.0, 0]), p1, np.array([0, 1.0]), 32)
                    pts = np.concatenate(
                        [_line(start, p0)[:-1], curve, _line(p1, np.array([x_exit, ROAD_HALF_LENGTH]))[1:]]
                    )
                else:
                    continue
                world = pts @ rotation.T
                stop_point = (np.array([stop_x, y_lane]) @ rotation.T) if junction else None
                paths[(a_index, k, turn)] = _make_path(world, stop_point, approach.phase, lateral_accel=2.5)
    return paths


@dataclass
class Agent:
    """One traffic participant. Sizes are the annotation box: length along heading, width, height."""

    agent_id: int
    label: str  # "vehicle" | "bicycle" | "pedestrian"
    category: str  # nuScenes category name
    length: float
    width: float
    height: float
    colours: np.ndarray  # [3, 3]: main, secondary, detail colours in [0, 1]
    path: Path | None = None
    s: float = 0.0
    speed: float = 0.0
    desired_speed: float = 10.0
    # Pedestrians: waypoint polyline, and the crossing they must wait at (index of the segment, phase).
    waypoints: np.ndarray | None = None
    crossings: dict[int, int] = field(default_factory=dict)
    segment: int = 0
    standing: bool = False
    x: float = 0.0
    y: float = 0.0
    yaw: float = 0.0
    vx: float = 0.0
    vy: float = 0.0
    done: bool = False


TURN_WEIGHTS = {"straight": 0.6, "right": 0.2, "left": 0.2}


def _by_start_lane(paths: dict[tuple[int, int, str], Path]) -> list[list[tuple[str, Path]]]:
    """Paths grouped by their start lane: a list of (movement, path) options per lane."""
    starts: dict[tuple[int, int], list[tuple[str, Path]]] = {}
    for (approach, lane, turn), path in paths.items():
        starts.setdefault((approach, lane), []).append((turn, path))
    return list(starts.values())


class TrafficLights:
    """Two-phase signal: east–west green, yellow, all red, north–south green, yellow, all red."""

    def __init__(self, rng: np.random.Generator) -> None:
        self.green = (float(rng.uniform(10, 18)), float(rng.uniform(10, 18)))
        self.yellow, self.all_red = 3.0, 1.5
        self.cycle = sum(self.green) + 2 * (self.yellow + self.all_red)
        self.offset = float(rng.uniform(0, self.cycle))

    def state(self, phase: int, t: float) -> str:
        """'green', 'yellow' or 'red' for the given phase at time t."""
        local = (t + self.offset) % self.cycle
        start = 0.0 if phase == 0 else self.green[0] + self.yellow + self.all_red
        if start <= local < start + self.green[phase]:
            return "green"
        if start + self.green[phase] <= local < start + self.green[phase] + self.yellow:
            return "yellow"
        return "red"


class Traffic:
    """Spawns, moves and retires agents; ``step()`` advances by ``SIM_DT``."""

    def __init__(self, town: Town, rng: np.random.Generator) -> None:
        self.town, self.rng = town, rng
        self.lights = TrafficLights(rng)
        # Per start lane (approach, lane): the movements that begin there.
        self.vehicle_starts = _by_start_lane(lane_paths(town))
        self.bicycle_starts = _by_start_lane(lane_paths(town, lateral_offset=1.1, lane="curb"))
        self.vehicle_rate = float(rng.uniform(0.10, 0.25))  # arrivals per second per start lane
        self.bicycle_rate = float(rng.uniform(0.02, 0.06))
        self.pedestrian_rate = float(rng.uniform(0.12, 0.4))
        self.t = -WARMUP_S
        self.agents: list[Agent] = []
        self.next_id = 1
        for _ in range(int(rng.integers(15, 40))):  # people already on the sidewalks
            self._spawn_pedestrian(anywhere=True)

    # --- spawning -----------------------------------------------------------------------------------

    def _entry_clear(self, path: Path, gap: float) -> bool:
        x0, y0 = path.points[0]
        return all((a.x - x0) ** 2 + (a.y - y0) ** 2 > gap**2 for a in self.agents if a.label != "pedestrian")

    def _spawn_on_path(self, label: str, starts: list[list[tuple[str, Path]]], rate: float) -> None:
        """Poisson arrivals at every start lane; a movement is drawn by TURN_WEIGHTS."""
        rng = self.rng
        for options in starts:
            if rng.random() > rate * SIM_DT:
                continue
            weights = np.array([TURN_WEIGHTS[turn] for turn, _ in options])
            turn_index = rng.choice(len(options), p=weights / weights.sum())
            path = options[turn_index][1]
            if not self._entry_clear(path, 14.0):
                continue
            agent = self._new_vehicle() if label == "vehicle" else self._new_bicycle()
            agent.path, agent.speed = path, agent.desired_speed * 0.9
            self._place_on_path(agent)
            self.agents.append(agent)

    def _new_vehicle(self) -> Agent:
        rng = self.rng
        probabilities = np.array([t[4] for t in VEHICLE_TYPES])
        category, lr, wr, hr, _ = VEHICLE_TYPES[rng.choice(len(VEHICLE_TYPES), p=probabilities)]
        body = CAR_COLOURS[rng.integers(len(CAR_COLOURS))] * rng.uniform(0.85, 1.1)
        cargo = np.array([0.85, 0.85, 0.83]) * rng.uniform(0.7, 1.05)
        colours = np.clip(np.stack([body, GLASS * rng.uniform(0.8, 1.3), cargo]), 0, 1)
        speed = rng.uniform(8.0, 13.0) * (0.85 if category != "vehicle.car" else 1.0)
        return self._agent(
            "vehicle", category, rng.uniform(*lr), rng.uniform(*wr), rng.uniform(*hr), colours, speed
        )

    def _new_bicycle(self) -> Agent:
        rng = self.rng
        shirt = rng.uniform(0.1, 0.95, size=3)
        colours = np.stack(
            [np.array([0.12, 0.12, 0.14]), shirt, np.array([0.85, 0.68, 0.55]) * rng.uniform(0.5, 1.1)]
        )
        return self._agent(
            "bicycle",
            "vehicle.bicycle",
            rng.uniform(1.6, 1.9),
            rng.uniform(0.55, 0.7),
            rng.uniform(1.6, 1.85),
            np.clip(colours, 0, 1),
            rng.uniform(3.5, 6.0),
        )

    def _agent(
        self,
        label: str,
        category: str,
        length: float,
        width: float,
        height: float,
        colours: np.ndarray,
        speed: float,
    ) -> Agent:
        agent = Agent(
            self.next_id,
            label,
            category,
            float(length),
            float(width),
            float(height),
            colours,
            desired_speed=float(speed),
        )
        self.next_id += 1
        return agent

    def _sidewalk_lines(self) -> list[tuple[np.ndarray, np.ndarray]]:
        """Centre lines of the sidewalk strips as (start, end) segments."""
        town = self.town
        off_ew = town.half_ew + town.sidewalk / 2
        lines = []
        for side in (-1, 1):
            lines.append(
                (np.array([-ROAD_HALF_LENGTH, side * off_ew]), np.array([ROAD_HALF_LENGTH, side * off_ew]))
            )
        if town.has_junction:
            off_ns = town.half_ns + town.sidewalk / 2
            y_start = -ROAD_HALF_LENGTH if town.layout == "cross" else off_ew
            for side in (-1, 1):
                lines.append(
                    (np.array([side * off_ns, y_start]), np.array([side * off_ns, ROAD_HALF_LENGTH]))
                )
        return lines

    def _spawn_pedestrian(self, anywhere: bool) -> None:
        rng, town = self.rng, self.town
        lines = self._sidewalk_lines()
        a, b = lines[rng.integers(len(lines))]
        if rng.random() < 0.5:
            a, b = b, a
        # Initial crowds stand anywhere along the strip; later arrivals walk in from the map edge.
        start = a + (b - a) * (rng.uniform(0.05, 0.95) if anywhere else rng.uniform(0.0, 0.05))
        start = start + rng.uniform(-0.4, 0.4, 2) * np.abs((b - a)[::-1] / np.linalg.norm(b - a))
        direction = (b - a) / np.linalg.norm(b - a)
        along_x = abs(direction[0]) > 0.5
        axis = 0 if along_x else 1
        waypoints = [start]
        crossings: dict[int, int] = {}
        # The road ahead at the junction: along x one crosses the north–south road (absent south of a tee).
        crosses_road = town.has_junction and not (town.layout == "tee" and along_x and start[1] < 0)
        if crosses_road and rng.random() < 0.6:
            half_cross = town.half_ns if along_x else town.half_ew
            corner = -np.sign(direction[axis]) * (half_cross + CROSSWALK_WIDTH / 2)
            if (corner - start[axis]) * direction[axis] > 0:  # the corner is ahead: cross on the zebra
                p_corner = start.copy()
                p_corner[axis] = corner
                p_far = p_corner.copy()
                p_far[axis] = -corner
                # The zebra crosses the other road: allowed when that road's traffic has red.
                crossings[len(waypoints)] = 1 if along_x else 0
                waypoints += [p_corner, p_far]
                if town.layout == "tee" and not along_x and direction[1] < 0:
                    direction = np.array(
                        [rng.choice([-1.0, 1.0]), 0.0]
                    )  # no sidewalk south: turn along the road
                start = p_far
        end = start.copy()
        end[0 if abs(direction[0]) > 0.5 else 1] = (
            np.sign(direction[0 if abs(direction[0]) > 0.5 else 1]) * ROAD_HALF_LENGTH
        )
        waypoints.append(end)
        agent = self._agent(
            "pedestrian",
            "human.pedestrian.adult",
            rng.uniform(0.5, 0.7),
            rng.uniform(0.5, 0.7),
            rng.uniform(1.55, 1.9),
            self._person_colours(),
            rng.uniform(1.0, 1.6),
        )
        if rng.random() < 0.08:
            agent.category, agent.height = "human.pedestrian.child", rng.uniform(1.1, 1.4)
            agent.length = agent.width = rng.uniform(0.4, 0.5)
        agent.waypoints, agent.crossings = np.array(waypoints), crossings
        agent.standing = rng.random() < 0.12
        agent.x, agent.y = waypoints[0]
        heading = waypoints[1] - waypoints[0]
        agent.yaw = math.atan2(heading[1], heading[0])
        self.agents.append(agent)

    def _person_colours(self) -> np.ndarray:
        rng = self.rng
        shirt = rng.uniform(0.05, 0.95, size=3)
        trousers = rng.uniform(0.05, 0.45) * np.ones(3) + rng.uniform(-0.05, 0.1, 3)
        skin = np.array([0.85, 0.68, 0.55]) * rng.uniform(0.45, 1.1)
        return np.clip(np.stack([shirt, trousers, skin]), 0, 1)

    # --- motion ---------------------------------------------------------------------------------------

    def _place_on_path(self, agent: Agent) -> None:
        assert agent.path is not None  # a vehicle's or a bicycle's
        x, y, h = agent.path.pose(agent.s)
        agent.x, agent.y, agent.yaw = float(x), float(y), float(h)
        agent.vx, agent.vy = agent.speed * math.cos(h), agent.speed * math.sin(h)

    def _gaps(self, movers: list[Agent]) -> np.ndarray:
        """Free distance to the nearest agent ahead in each mover's corridor (inf when clear)."""
        everyone = self.agents
        px = np.array([a.x for a in everyone])
        py = np.array([a.y for a in everyone])
        half_l = np.array([a.length / 2 for a in everyone])
        half_w = np.array([a.width / 2 for a in everyone])
        gaps = np.full(len(movers), np.inf)
        for i, a in enumerate(movers):
            # Look along the heading a little ahead, so curves see what is in the turn.
            c, s = math.cos(a.yaw), math.sin(a.yaw)
            dx, dy = px - a.x, py - a.y
            lon = c * dx + s * dy
            lat = -s * dx + c * dy
            corridor = (lon > 0.1) & (lon < 45) & (np.abs(lat) < a.width / 2 + half_w + 0.4 + 0.01 * lon)
            if np.any(corridor):
                gaps[i] = float(np.min(lon[corridor] - half_l[corridor])) - a.length / 2
        return gaps

    def step(self) -> None:
        """Advance every agent by ``SIM_DT``, spawn arrivals and retire those that left the map."""
        self._spawn_on_path("vehicle", self.vehicle_starts, self.vehicle_rate)
        self._spawn_on_path("bicycle", self.bicycle_starts, self.bicycle_rate)
        if self.rng.random() < self.pedestrian_rate * SIM_DT:
            self._spawn_pedestrian(anywhere=False)
        movers = [a for a in self.agents if a.path is not None]
        gaps = self._gaps(movers)
        for agent, gap in zip(movers, gaps, strict=True):
            self._drive(agent, gap)
        for agent in self.agents:
            if agent.waypoints is not None:
                self._walk(agent)
        self.agents = [a for a in self.agents if not a.done]
        self.t += SIM_DT

    def _drive(self, agent: Agent, gap: float) -> None:
        """Intelligent Driver Model towards the lower of the desired speed and the path's curve limit."""
        path = agent.path
        assert path is not None  # a vehicle's or a bicycle's
        v = agent.speed
        v0 = min(agent.desired_speed, float(np.interp(agent.s, path.s, path.speed_limit)))
        a_max, b, s0, headway = 1.6, 2.2, 2.0, 1.3
        leader_gap, leader_speed = gap, 0.0 if math.isfinite(gap) else v
        if path.stop_s is not None and agent.s < path.stop_s:
            light = self.lights.state(path.phase, self.t)
            to_line = path.stop_s - agent.s - agent.length / 2
            must_stop = light == "red" or (light == "yellow" and to_line > v * v / (2 * b) + 1.0)
            if must_stop and to_line < leader_gap:
                leader_gap, leader_speed = max(to_line, 0.05), 0.0
        interaction = 0.0
        if math.isfinite(leader_gap):
            s_star = s0 + v * headway + v * (v - leader_speed) / (2 * math.sqrt(a_max * b))
            interaction = (max(s_star, 0.0) / max(leader_gap, 0.05)) ** 2
        accel = a_max * (1 - (v / max(v0, 0.1)) ** 4 - interaction)
        accel = max(accel, -7.0)
        agent.speed = max(0.0, v + accel * SIM_DT)
        agent.s += agent.speed * SIM_DT
        if agent.s >= path.length:
            agent.done = True
            return
        self._place_on_path(agent)

    def _walk(self, agent: Agent) -> None:
        waypoints = agent.waypoints
        assert waypoints is not None  # a pedestrian's
        if agent.standing or agent.segment >= len(waypoints) - 1:
            agent.vx = agent.vy = 0.0
            if agent.segment >= len(waypoints) - 1:
                agent.done = True
            return
        target = waypoints[agent.segment + 1]
        phase = agent.crossings.get(agent.segment)
        position = np.array([agent.x, agent.y])
        at_curb = phase is not None and np.linalg.norm(position - waypoints[agent.segment]) < 0.3
        if at_curb and phase is not None and self.lights.state(phase, self.t) != "red":
            # Step onto the zebra only while the crossed traffic has red.
            agent.vx = agent.vy = 0.0
            return
        delta = target - position
        distance = float(np.linalg.norm(delta))
        step = agent.desired_speed * SIM_DT
        if distance <= step:
            agent.x, agent.y = float(target[0]), float(target[1])
            agent.segment += 1
        else:
            agent.x += float(delta[0] / distance * step)
            agent.y += float(delta[1] / distance * step)
        agent.yaw = math.atan2(delta[1], delta[0])
        agent.vx = agent.desired_speed * math.cos(agent.yaw)
        agent.vy = agent.desired_speed * math.sin(agent.yaw)


def agent_meshes(agents: list[Agent]) -> BoxMeshes:
    """Box meshes of agents: vehicles as a body with a glass cabin (trucks: cab + cargo box, buses: a body
    with a window band), bicycles as a frame with a rider, pedestrians as legs, torso and head."""
    rows: list[list[float]] = []
    for a in agents:
        c, s = math.cos(a.yaw), math.sin(a.yaw)

        def part(
            dx: float,
            dz0: float,
            dz1: float,
            length: float,
            width: float,
            top: np.ndarray,
            side: np.ndarray,
            agent: Agent = a,
            c: float = c,
            s: float = s,
        ) -> None:
            rows.append(
                [
                    agent.x + c * dx,
                    agent.y + s * dx,
                    dz0,
                    dz1,
                    length,
                    width,
                    agent.yaw,
                    *top,
                    *side,
                    agent.agent_id,
                ]
            )

        main, second, detail = a.colours
        L, W, H = a.length, a.width, a.height
        if a.label == "vehicle":
            if a.category == "vehicle.bus.rigid":
                part(0.0, 0.0, 0.62 * H, L, W, main, main)
                part(0.0, 0.62 * H, H, L * 0.99, W * 0.98, detail, second)
            elif a.category == "vehicle.truck" and L > 6.0:
                part(L * 0.38, 0.0, H * 0.8, L * 0.24, W * 0.98, main, main)
                part(-L * 0.12, 0.0, H, L * 0.76, W, detail, detail)
            else:
                part(0.0, 0.0, 0.55 * H, L, W, main, main)
                cabin = 0.5 if a.category == "vehicle.car" and H < 1.65 else 0.62
                part(-0.06 * L, 0.55 * H, H, L * cabin, W * 0.9, main, second)
        elif a.label == "bicycle":
            part(0.0, 0.0, 0.95, L, 0.12, main, main)
            part(-0.1, 0.95, H - 0.25, 0.32, W * 0.8, second, second)
            part(-0.05, H - 0.25, H, 0.22, 0.22, detail * 0.5, detail)
        else:
            part(0.0, 0.0, 0.5 * H, L * 0.5, W * 0.6, main * 0.6 + second * 0.4, second)
            part(0.0, 0.5 * H, 0.87 * H, L * 0.6, W * 0.85, main, main)
            part(0.0, 0.87 * H, H, 0.22, 0.22, second * 0.4, detail)
    if not rows:
        return BoxMeshes.empty()
    arr = np.asarray(rows, dtype=np.float64)
    return BoxMeshes(
        arr[:, 0:2],
        arr[:, 2:4],
        arr[:, 4:6],
        arr[:, 6],
        arr[:, 7:10],
        arr[:, 10:13],
        arr[:, 13].astype(np.int64),
        np.zeros(len(arr), bool),
    )

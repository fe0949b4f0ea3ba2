"""A privileged Push-T expert that plans every push in an exact copy of the simulator.

Each plan: candidate contacts every ~10 px along the T's outline, each with a pre-contact point a
few px out along the outward normal. Every candidate is scored by simulating, in a fresh pymunk
space built exactly like gym-pusht's, straight pushes along the inward normal at a few speeds
(finer near the goal) for up to 8 steps. The cost of a block pose is the mean distance between a
dozen points of the T at that pose and at the goal pose; the chosen push (contact, speed, number
of steps) removes the most cost per control step, the steps to travel there included, and a push
that reaches success (coverage checked exactly) beats all others. The agent reaches the chosen
pre-contact point along the shortest path of a visibility graph over the corners of the T grown
by a safety margin (backing away first when it touches the T), aiming a fixed distance ahead
along the path. On arrival the push is simulated again from the true state, so the executed
steps are the simulated ones; then it replans.

Physics facts relied on (gym-pusht 0.1.8): shape friction is 0 (a push acts along the contact
normal), space damping 0 (the block moves only while pushed), and the block's angle must be set
before its position when copying a pose.

    python -m envs.experts.pusht --seeds 0:100
"""

from __future__ import annotations

import argparse
import heapq
import math
import time
from collections import deque
from dataclasses import dataclass

import numpy as np
import pymunk
from gym_pusht.envs.pusht import PushTEnv
from shapely.geometry import Polygon
from shapely.geometry.polygon import orient
from shapely.ops import unary_union

from envs.base import parse_seeds
from envs.episode import wilson_interval
from envs.pusht_env import PushTTaskEnv
from envs.tasks import get_task

# ---- tuning ------------------------------------------------------------------------------

CONTACT_SPACING = 10.0      # px between candidate contacts along the outline
CONTACT_GAP = 3.0           # px between agent and T at the pre-contact point
GROW_MARGIN = 8.0           # px of clearance (beyond the agent radius) kept while travelling
PUSH_STEPS = 8              # longest simulated push, control steps
LOOKAHEAD = 30.0            # px ahead of the agent along its path
TRAVEL_SPEED = 15.0         # px per step reached with LOOKAHEAD (P-tracking a point 30 px ahead)
SETTLE_STEPS = 3            # steps to settle onto a pre-contact point after travelling
ARRIVAL_TOLERANCE = 3.0     # px from the pre-contact point that counts as arrived
CONTINUE_RADIUS = 6.0       # px: pre-contact this close to the agent is reached directly
COVERAGE_CHECK_COST = 8.0   # px: poses with a lower cost get their exact coverage checked
BLOCK_MOVED_TOLERANCE = (0.5, 0.01)  # px, rad: the block moved under a travelling plan
TRAVEL_STEP_SLACK = 15      # extra steps a travel may take before replanning
TOUCH_MARGIN = 1.5          # px beyond the agent radius that counts as touching the T
BACK_OFF_CLEARANCE = 6.0    # px beyond the agent radius to back away to when touching
SPEED_PER_COST = 0.1        # base push speed (px/step) per px of cost ...
MIN_BASE_SPEED, MAX_BASE_SPEED = 1.0, 8.0  # ... within these bounds
TIE_TOLERANCE = 1e-6        # plans this close in rate are tie-broken by the rng
SUCCESS_RATE = 1e6          # rate given to a push that reaches success
MAX_DECISIONS_PER_STEP = 8  # replans within one control step before holding still
ARENA = (0.0, 512.0)        # action range, px


# ---- small geometry ----------------------------------------------------------------------

def rotation(angle: float) -> np.ndarray:
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[c, -s], [s, c]])


def to_world(local_points: np.ndarray, pose: np.ndarray) -> np.ndarray:
    """Body-frame points (..., 2) to world points for a block pose (x, y, angle)."""
    return local_points @ rotation(pose[2]).T + pose[:2]


def point_segment_distance(p: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Distance from points p to segments a-b (all broadcast over leading axes, last axis 2)."""
    ab = b - a
    t = np.einsum("...i,...i->...", p - a, ab) / np.maximum(np.einsum("...i,...i->...", ab, ab),
                                                            1e-12)
    closest = a + np.clip(t, 0.0, 1.0)[..., None] * ab
    return np.linalg.norm(p - closest, axis=-1)


def _cross(o: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return (a[..., 0] - o[..., 0]) * (b[..., 1] - o[..., 1]) - (a[..., 1] - o[..., 1]) * (
        b[..., 0] - o[..., 0])


def segment_polyline_clearance(p: np.ndarray, q: np.ndarray, vertices: np.ndarray) -> np.ndarray:
    """Distance from each segment p[i]-q[i] (S, 2) to a closed polygon's outline (V, 2): (S,)."""
    a, b = vertices, np.roll(vertices, -1, axis=0)
    p_, q_ = p[:, None, :], q[:, None, :]
    a_, b_ = a[None], b[None]
    crosses = ((_cross(p_, q_, a_) * _cross(p_, q_, b_) < 0)
               & (_cross(a_, b_, p_) * _cross(a_, b_, q_) < 0))
    distance = np.minimum.reduce([
        point_segment_distance(p_, a_, b_), point_segment_distance(q_, a_, b_),
        point_segment_distance(a_, p_, q_), point_segment_distance(b_, p_, q_)])
    return np.where(crosses, 0.0, distance).min(axis=1)


def point_polyline_distance(points: np.ndarray, vertices: np.ndarray) -> np.ndarray:
    return segment_polyline_clearance(points, points, vertices)


# ---- the T in its body frame -------------------------------------------------------------

@dataclass(frozen=True)
class TeeModel:
    """Body-frame geometry the planner needs, derived from gym-pusht's block shapes."""

    outline: np.ndarray          # (V, 2) counter-clockwise outline of the T
    grown: np.ndarray            # (V, 2) outline grown by agent radius + margin (mitred)
    cost_points: np.ndarray      # (P, 2) points compared between current and goal pose
    contacts: np.ndarray         # (C, 2) candidate contact points on the outline
    normals: np.ndarray          # (C, 2) outward unit normals there
    agent_radius: float
    grow_radius: float           # clearance kept from the T while travelling
    pre_contact_offset: float    # agent centre to outline where a push starts
    approach_offset: float       # where the straight final leg onto the pre-contact point starts

    @classmethod
    def from_env(cls, raw: PushTEnv) -> TeeModel:
        shapes = [np.array([tuple(v) for v in shape.get_vertices()]) for shape in raw.block.shapes]
        union = orient(unary_union([Polygon(s) for s in shapes]).simplify(0.0), sign=1.0)
        outline = np.array(union.exterior.coords[:-1])
        agent_radius = float(next(iter(raw.agent.shapes)).radius)
        grow_radius = agent_radius + GROW_MARGIN
        grown = np.array(union.buffer(grow_radius, join_style="mitre").exterior.coords[:-1])
        pre_contact_offset, approach_offset = agent_radius + CONTACT_GAP, grow_radius + 1.0
        contacts, normals = _outline_contacts(outline, CONTACT_SPACING)
        # keep contacts whose pre-contact point fits the agent and whose approach point lies
        # outside the grown T, so the last leg runs straight along the normal
        keep = ((point_polyline_distance(contacts + normals * pre_contact_offset, outline)
                 > pre_contact_offset - 0.5)
                & (point_polyline_distance(contacts + normals * approach_offset, outline)
                   > grow_radius - 0.5))
        return cls(outline, grown, _cost_points(shapes), contacts[keep], normals[keep],
                   agent_radius, grow_radius, pre_contact_offset, approach_offset)


def _outline_contacts(outline: np.ndarray, spacing: float) -> tuple[np.ndarray, np.ndarray]:
    contacts, normals = [], []
    for a, b in zip(outline, np.roll(outline, -1, axis=0), strict=True):
        edge = b - a
        length = float(np.linalg.norm(edge))
        n_points = max(1, round(length / spacing))
        normal = np.array([edge[1], -edge[0]]) / length  # outward for a CCW outline
        for i in range(n_points):
            contacts.append(a + edge * (i + 0.5) / n_points)
            normals.append(normal)
    return np.array(contacts), np.array(normals)


def _cost_points(shapes: list[np.ndarray]) -> np.ndarray:
    """Each rectangle's corners plus two points on its long axis: a dozen points for the T."""
    points = []
    for corners in shapes:
        centre = corners.mean(axis=0)
        sides = [corners[1] - corners[0], corners[2] - corners[1]]
        long_side = max(sides, key=np.linalg.norm)
        points.extend(corners)
        points.extend([centre - long_side / 4, centre + long_side / 4])
    return np.unique(np.round(np.array(points), 9), axis=0)


# ---- an exact copy of the simulator ------------------------------------------------------

@dataclass(frozen=True)
class SimState:
    agent_pos: tuple[float, float]
    agent_vel: tuple[float, float]
    block_pose: np.ndarray  # x, y, angle

    @classmethod
    def read(cls, raw: PushTEnv) -> SimState:
        block = raw.block
        return cls(tuple(raw.agent.position), tuple(raw.agent.velocity),
                   np.array([*block.position, block.angle]))


class PhysicsCopy:
    """Builds, per rollout, a fresh pymunk space the way gym-pusht does (same bodies, order and
    solver settings) and steps it with the same PD arithmetic, so rollouts match the env."""

    def __init__(self, raw: PushTEnv) -> None:
        self._raw = raw
        self._kp, self._kv, self._dt = raw.k_p, raw.k_v, raw.dt
        self._substeps = int(1 / (raw.dt * raw.control_hz))

    def rollout(self, start: SimState, targets: np.ndarray) -> np.ndarray:
        """Block poses (K, 3) after each of the K control steps toward `targets` (K, 2)."""
        space, agent, block = self._build(start)
        poses = np.empty((len(targets), 3))
        kp, kv, dt = self._kp, self._kv, self._dt
        for k, (tx, ty) in enumerate(targets.tolist()):
            for _ in range(self._substeps):
                # gym-pusht's PD step, in the same float operations (bit-identical results)
                px, py = agent.position
                vx, vy = agent.velocity
                agent.velocity = (vx + (kp * (tx - px) + kv * (0.0 - vx)) * dt,
                                  vy + (kp * (ty - py) + kv * (0.0 - vy)) * dt)
                space.step(dt)
            x, y = block.position
            poses[k] = (x, y, block.angle)
        return poses

    def _build(self, start: SimState) -> tuple[pymunk.Space, pymunk.Body, pymunk.Body]:
        raw_space = self._raw.space
        space = pymunk.Space()
        space.gravity = raw_space.gravity
        space.damping = raw_space.damping
        space.iterations = raw_space.iterations
        space.collision_slop = raw_space.collision_slop
        space.collision_bias = raw_space.collision_bias
        space.collision_persistence = raw_space.collision_persistence
        for shape in raw_space.shapes:  # insertion order, as in gym-pusht's _setup
            if shape.body is raw_space.static_body:
                space.add(pymunk.Segment(space.static_body, shape.a, shape.b, shape.radius))
        radius = next(iter(self._raw.agent.shapes)).radius
        agent = PushTEnv.add_circle(space, start.agent_pos, radius)
        agent.velocity = start.agent_vel
        block, _ = PushTEnv.add_tee(space, (256, 300), 0)
        if self._raw.block_cog is not None:
            block.center_of_gravity = self._raw.block_cog
        block.angle = float(start.block_pose[2])  # angle first: it rotates about the centre of mass
        block.position = (float(start.block_pose[0]), float(start.block_pose[1]))
        return space, agent, block


# ---- paths around the T ------------------------------------------------------------------

@dataclass(frozen=True)
class VisibilityGraph:
    """Shortest paths from one start around the T, through the corners of the grown T.

    A segment is usable when it keeps `clearance` from the T's outline; segments leaving the
    start need only `start_clearance` (the agent may start closer than the margin)."""

    start: np.ndarray
    nodes: np.ndarray            # grown-T corners inside the arena
    node_dist: np.ndarray        # path length start -> node
    node_prev: np.ndarray        # previous node on that path (-1: the start)
    outline: np.ndarray
    clearance: float
    start_clearance: float

    @classmethod
    def build(cls, start: np.ndarray, outline: np.ndarray, grown: np.ndarray, clearance: float,
              start_clearance: float) -> VisibilityGraph:
        nodes = grown[np.all((grown >= ARENA[0]) & (grown <= ARENA[1]), axis=1)]
        ii, jj = np.triu_indices(len(nodes), 1)
        visible = np.zeros((len(nodes), len(nodes)), dtype=bool)
        visible[ii, jj] = segment_polyline_clearance(nodes[ii], nodes[jj], outline) >= clearance
        visible |= visible.T
        from_start = cls._straight_lengths(start, nodes, outline, start_clearance)
        edges = np.where(visible, np.linalg.norm(nodes[:, None] - nodes[None], axis=-1), np.inf)
        dist, prev = _dijkstra(from_start, edges)
        return cls(start, nodes, dist, prev, outline, clearance, start_clearance)

    def lengths_to(self, goals: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Path length to each goal (G,) and the last node before it (-1: straight from start)."""
        direct = self._straight_lengths(self.start, goals, self.outline, self.start_clearance)
        if len(self.nodes) == 0:
            return direct, np.full(len(goals), -1)
        gi, ni = (a.ravel() for a in np.meshgrid(np.arange(len(goals)), np.arange(len(self.nodes)),
                                                 indexing="ij"))
        visible = (segment_polyline_clearance(goals[gi], self.nodes[ni], self.outline)
                   >= self.clearance).reshape(len(goals), len(self.nodes))
        via = np.where(visible, self.node_dist[None]
                       + np.linalg.norm(goals[:, None] - self.nodes[None], axis=-1), np.inf)
        last = via.argmin(axis=1)
        via_best = via[np.arange(len(goals)), last]
        straight = direct <= via_best
        return np.where(straight, direct, via_best), np.where(straight, -1, last)

    def path_to(self, goal: np.ndarray, last_node: int) -> list[np.ndarray]:
        chain, node = [], last_node
        while node >= 0:
            chain.append(self.nodes[node])
            node = int(self.node_prev[node])
        return [self.start, *reversed(chain), goal]

    @staticmethod
    def _straight_lengths(start: np.ndarray, goals: np.ndarray, outline: np.ndarray,
                          clearance: float) -> np.ndarray:
        clear = segment_polyline_clearance(np.broadcast_to(start, goals.shape), goals,
                                           outline) >= clearance
        return np.where(clear, np.linalg.norm(goals - start, axis=1), np.inf)


def _dijkstra(start_cost: np.ndarray, edge_cost: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    dist = start_cost.copy()
    prev = np.full(len(dist), -1)
    done = np.zeros(len(dist), dtype=bool)
    heap = [(d, i) for i, d in enumerate(dist) if np.isfinite(d)]
    heapq.heapify(heap)
    while heap:
        d, i = heapq.heappop(heap)
        if done[i]:
            continue
        done[i] = True
        for j in np.flatnonzero(np.isfinite(edge_cost[i]) & ~done):
            if d + edge_cost[i, j] < dist[j]:
                dist[j] = d + edge_cost[i, j]
                prev[j] = i
                heapq.heappush(heap, (dist[j], j))
    return dist, prev


@dataclass(frozen=True)
class Routes:
    """Collision-free routes from the agent to every candidate's pre-contact point."""

    agent: np.ndarray
    pre_contacts: np.ndarray     # (C, 2)
    approaches: np.ndarray       # (C, 2) last point of the graph path, on the normal
    lengths: np.ndarray          # (C,) route length; inf where unreachable or not a candidate
    direct: np.ndarray           # (C,) reached straight from the agent (continuing a push)
    last_nodes: np.ndarray       # (C,) graph node before the approach point (-1: none)
    prefix: tuple[np.ndarray, ...]  # back-off waypoints before the graph's start
    graph: VisibilityGraph | None

    def steps(self, i: int) -> int:
        """Estimated control steps to reach candidate i's pre-contact point."""
        if self.direct[i]:
            return 1
        return math.ceil(self.lengths[i] / TRAVEL_SPEED) + SETTLE_STEPS

    def path(self, i: int) -> list[np.ndarray]:
        if self.direct[i]:
            return [self.agent, self.pre_contacts[i]]
        return [*self.prefix, *self.graph.path_to(self.approaches[i], int(self.last_nodes[i])),
                self.pre_contacts[i]]


def plan_routes(agent: np.ndarray, tee: TeeModel, pose: np.ndarray, pre_contacts: np.ndarray,
                approaches: np.ndarray, candidates: np.ndarray) -> Routes:
    n = len(pre_contacts)
    lengths, last_nodes = np.full(n, np.inf), np.full(n, -1)
    direct = np.zeros(n, dtype=bool)
    direct[candidates] = np.linalg.norm(pre_contacts[candidates] - agent, axis=1) < CONTINUE_RADIUS
    lengths[direct] = np.linalg.norm(pre_contacts[direct] - agent, axis=1)
    outline = to_world(tee.outline, pose)
    prefix, start = _leave_contact(agent, outline, tee.agent_radius)
    far = candidates[~direct[candidates]]
    if len(far) == 0:
        return Routes(agent, pre_contacts, approaches, lengths, direct, last_nodes, prefix, None)
    start_distance = float(point_polyline_distance(start[None], outline)[0])
    clearance = tee.grow_radius - 0.5
    graph = VisibilityGraph.build(start, outline, to_world(tee.grown, pose), clearance,
                                  min(clearance, start_distance - 0.5))
    graph_lengths, last_nodes[far] = graph.lengths_to(approaches[far])
    prefix_length = float(np.linalg.norm(start - agent))  # zero unless backing off first
    final_leg = np.linalg.norm(pre_contacts[far] - approaches[far], axis=1)
    lengths[far] = prefix_length + graph_lengths + final_leg
    return Routes(agent, pre_contacts, approaches, lengths, direct, last_nodes, prefix, graph)


def _leave_contact(agent: np.ndarray, outline: np.ndarray,
                   agent_radius: float) -> tuple[tuple[np.ndarray, ...], np.ndarray]:
    """Back-off waypoints and the graph start: straight away from the T when touching it."""
    nearest = _nearest_outline_point(agent, outline)
    distance = float(np.linalg.norm(agent - nearest))
    if distance >= agent_radius + TOUCH_MARGIN:
        return (), agent
    away = (agent - nearest) / max(distance, 1e-9)
    return (agent,), agent + away * (agent_radius + BACK_OFF_CLEARANCE - distance)


def _nearest_outline_point(point: np.ndarray, outline: np.ndarray) -> np.ndarray:
    a, b = outline, np.roll(outline, -1, axis=0)
    ab = b - a
    t = np.clip(np.einsum("ij,ij->i", point - a, ab) / np.einsum("ij,ij->i", ab, ab), 0.0, 1.0)
    closest = a + t[:, None] * ab
    return closest[np.linalg.norm(closest - point, axis=1).argmin()]


class PathFollower:
    """Tracks a polyline by aiming a fixed arc length ahead of the agent's nearest point on it."""

    def __init__(self, waypoints: list[np.ndarray], lookahead: float) -> None:
        self._points = np.array(waypoints, dtype=np.float64)
        self._lengths = np.linalg.norm(np.diff(self._points, axis=0), axis=1)
        self._arc = np.concatenate([[0.0], np.cumsum(self._lengths)])
        self._lookahead = lookahead
        self._progress = 0.0

    @property
    def length(self) -> float:
        return float(self._arc[-1])

    def target(self, agent: np.ndarray) -> np.ndarray:
        self._progress = max(self._progress, self._nearest_arc(agent))
        return self._point_at(self._progress + self._lookahead)

    def _nearest_arc(self, agent: np.ndarray) -> float:
        a, ab = self._points[:-1], np.diff(self._points, axis=0)
        t = np.clip(np.einsum("ij,ij->i", agent - a, ab) / np.maximum(self._lengths ** 2, 1e-12),
                    0.0, 1.0)
        i = int(np.linalg.norm(a + t[:, None] * ab - agent, axis=1).argmin())
        return float(self._arc[i] + t[i] * self._lengths[i])

    def _point_at(self, arc: float) -> np.ndarray:
        if arc >= self._arc[-1]:
            return self._points[-1].copy()
        i = int(np.searchsorted(self._arc, arc, side="right") - 1)
        t = (arc - self._arc[i]) / max(self._lengths[i], 1e-12)
        return self._points[i] + t * (self._points[i + 1] - self._points[i])


# ---- the expert --------------------------------------------------------------------------

@dataclass(frozen=True)
class PushPlan:
    contact: int                 # index into TeeModel.contacts
    pre_contact: np.ndarray      # world point where the push starts
    direction: np.ndarray        # unit push direction (the inward normal)
    speed: float                 # px per control step of the target
    steps: int                   # control steps of pushing
    travel_steps: int            # estimated control steps to reach pre_contact
    rate: float                  # planned cost removed per control step, travel included


def push_targets(pre_contact: np.ndarray, direction: np.ndarray, speed: float) -> np.ndarray:
    """PUSH_STEPS targets of a straight push: from the contact, `speed` px further each step."""
    advance = CONTACT_GAP + speed * np.arange(1, PUSH_STEPS + 1)
    return pre_contact + advance[:, None] * direction


def push_speeds(cost: float) -> tuple[float, ...]:
    """A few push speeds (px per step), finer as the block nears the goal (cost in px)."""
    base = float(np.clip(SPEED_PER_COST * cost, MIN_BASE_SPEED, MAX_BASE_SPEED))
    return (0.5 * base, base, 2.0 * base)


class PushTExpert:
    """Scripted Push-T expert reading the privileged simulator state of `env`."""

    def __init__(self, env: PushTTaskEnv, rng: np.random.Generator) -> None:
        self.env = env
        self._raw = env.raw
        self._tee = TeeModel.from_env(self._raw)
        self._physics = PhysicsCopy(self._raw)
        goal_pose = np.asarray(self._raw.goal_pose, dtype=np.float64)
        self._goal_points = to_world(self._tee.cost_points, goal_pose)
        self._goal_polygon = Polygon(to_world(self._tee.outline, goal_pose))
        self._entropy = int(rng.integers(2**63))
        self.reset(0)

    # ---- Expert protocol ---------------------------------------------------------------

    def reset(self, seed: int) -> None:
        """Forget any plan; an episode's tie-breaking depends only on `seed` and the rng."""
        self._rng = np.random.default_rng([self._entropy, int(seed)])
        self._plan: PushPlan | None = None
        self._follower: PathFollower | None = None
        self._planned_pose = np.zeros(3)
        self._travel_steps = 0
        self._travel_budget = 0
        self._banned: set[int] = set()
        self._queue: deque[np.ndarray] = deque()

    def act(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        del obs  # privileged: the simulator state is read directly
        state = SimState.read(self._raw)
        for _ in range(MAX_DECISIONS_PER_STEP):
            action = self._decide(state)
            if action is not None:
                return action
        return np.array(state.agent_pos)

    # ---- cost --------------------------------------------------------------------------

    def cost(self, block_pose: np.ndarray) -> float:
        """Mean distance (px) between the T's cost points at `block_pose` and at the goal."""
        points = to_world(self._tee.cost_points, block_pose)
        return float(np.linalg.norm(points - self._goal_points, axis=-1).mean())

    def coverage(self, block_pose: np.ndarray) -> float:
        """gym-pusht's coverage: area of the T inside the goal T over the goal T's area."""
        block = Polygon(to_world(self._tee.outline, block_pose))
        return block.intersection(self._goal_polygon).area / self._goal_polygon.area

    # ---- one decision ------------------------------------------------------------------

    def _decide(self, state: SimState) -> np.ndarray | None:
        """The next action, or None when the plan changed and the decision must be redone."""
        if self._queue:
            return self._queue.popleft()
        needs_plan = self._plan is None or not self._travel_still_valid(state)
        if needs_plan and not self._replan(state):
            self._banned.clear()
            return np.array(state.agent_pos)  # nothing reachable helps: hold still
        if self._arrived(state):
            self._start_push(state)
            return None
        self._travel_steps += 1
        return self._follower.target(np.array(state.agent_pos))

    def _replan(self, state: SimState) -> bool:
        found = self._best_plan(state)
        self._plan = found[0] if found else None
        self._planned_pose = state.block_pose.copy()
        self._travel_steps = 0
        if found is None:
            return False
        self._follower = PathFollower(found[1], LOOKAHEAD)
        self._travel_budget = int(self._follower.length / TRAVEL_SPEED) + TRAVEL_STEP_SLACK
        return True

    def _best_plan(self, state: SimState) -> tuple[PushPlan, list[np.ndarray]] | None:
        """The push with the highest simulated progress rate, and the path to its start."""
        tee, pose = self._tee, state.block_pose
        contacts = to_world(tee.contacts, pose)
        normals = tee.normals @ rotation(pose[2]).T
        pre_contacts = contacts + normals * tee.pre_contact_offset
        candidates = np.array([i for i in range(len(contacts)) if i not in self._banned
                               and _inside_arena(pre_contacts[i])], dtype=int)
        routes = plan_routes(np.array(state.agent_pos), tee, pose, pre_contacts,
                             contacts + normals * tee.approach_offset, candidates)
        current = self.cost(pose)
        best: PushPlan | None = None
        for i in candidates[np.isfinite(routes.lengths[candidates])]:
            start = SimState(tuple(pre_contacts[i]), (0.0, 0.0), pose)
            for speed in push_speeds(current):
                targets = push_targets(pre_contacts[i], -normals[i], speed)
                steps, rate = self._best_prefix(self._physics.rollout(start, targets), current,
                                                routes.steps(i))
                if steps > 0 and self._better(rate, best):
                    best = PushPlan(int(i), pre_contacts[i], -normals[i], speed, steps,
                                    routes.steps(i), rate)
        return None if best is None else (best, routes.path(best.contact))

    def _better(self, rate: float, best: PushPlan | None) -> bool:
        if best is None or rate > best.rate + TIE_TOLERANCE:
            return True
        return rate >= best.rate - TIE_TOLERANCE and bool(self._rng.random() < 0.5)

    def _best_prefix(self, poses: np.ndarray, current: float,
                     steps_before: int) -> tuple[int, float]:
        """The prefix of a push (steps, rate) removing the most cost per control step (travel
        included); a prefix ending in success beats every other, shorter ones first."""
        best_steps, best_rate = 0, 0.0
        for k, pose in enumerate(poses, start=1):
            cost = self.cost(pose)
            if cost < COVERAGE_CHECK_COST and self.coverage(pose) > self.env.success_threshold:
                return k, SUCCESS_RATE - (steps_before + k)
            rate = (current - cost) / (steps_before + k)
            if rate > best_rate:
                best_steps, best_rate = k, rate
        return best_steps, best_rate

    # ---- executing ---------------------------------------------------------------------

    def _travel_still_valid(self, state: SimState) -> bool:
        moved = np.abs(state.block_pose - self._planned_pose)
        return (moved[:2].max() <= BLOCK_MOVED_TOLERANCE[0]
                and moved[2] <= BLOCK_MOVED_TOLERANCE[1]
                and self._travel_steps <= self._travel_budget)

    def _arrived(self, state: SimState) -> bool:
        distance = np.linalg.norm(np.array(state.agent_pos) - self._plan.pre_contact)
        return float(distance) <= ARRIVAL_TOLERANCE

    def _start_push(self, state: SimState) -> None:
        """Re-simulate the planned push from the true state and queue its best execution; if
        it no longer helps, ban that contact until a push succeeds and let the next decision
        replan."""
        plan = self._plan
        current = self.cost(state.block_pose)
        best_targets, best_rate = None, 0.0
        for speed in push_speeds(current):
            targets = push_targets(plan.pre_contact, plan.direction, speed)
            steps, rate = self._best_prefix(self._physics.rollout(state, targets), current,
                                            plan.travel_steps)
            if steps > 0 and rate > best_rate:
                best_targets, best_rate = targets[:steps], rate
        self._plan = None
        if best_targets is None:
            self._banned.add(plan.contact)
            return
        self._banned.clear()
        self._queue.extend(best_targets)


def _inside_arena(point: np.ndarray) -> bool:
    return bool(np.all((point >= ARENA[0]) & (point <= ARENA[1])))


# ---- measurement -------------------------------------------------------------------------

@dataclass(frozen=True)
class EpisodeResult:
    seed: int
    success: bool
    steps: int
    max_coverage: float
    seconds: float               # wall clock, env stepping included
    cpu_seconds: float           # this process's CPU time (the machine may be shared)


def run_episode(env: PushTTaskEnv, expert: PushTExpert, seed: int) -> EpisodeResult:
    start, start_cpu = time.perf_counter(), time.process_time()
    obs = env.reset(seed)
    expert.reset(seed)
    for _ in range(env.spec.max_steps):
        result = env.step(expert.act(obs))
        obs = result.obs
        if result.done:
            break
    score = env.score()
    return EpisodeResult(seed, bool(score["success"]), env.steps, score["coverage"],
                         time.perf_counter() - start, time.process_time() - start_cpu)


def summarize(results: list[EpisodeResult]) -> str:
    n = len(results)
    wins = sum(r.success for r in results)
    low, high = wilson_interval(wins, n)
    steps = np.array([r.steps for r in results])  # a failure counts max_steps
    seconds = np.array([r.seconds for r in results])
    cpu = np.array([r.cpu_seconds for r in results])
    failed = [r.seed for r in results if not r.success]
    return (f"success {wins}/{n} = {wins / n:.3f} (95% Wilson {low:.3f}-{high:.3f}); "
            f"episode length mean {steps.mean():.1f} p90 {np.percentile(steps, 90):.0f} "
            f"max {steps.max()}; seconds/episode mean {seconds.mean():.2f} "
            f"max {seconds.max():.2f} (CPU mean {cpu.mean():.2f} max {cpu.max():.2f}); "
            f"failed seeds {failed}")


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description="Run the scripted Push-T expert on seeds.")
    parser.add_argument("--seeds", default="0:100", help="e.g. 0:100 or 100000:100020 or 1,5,9")
    parser.add_argument("--rng-seed", type=int, default=0)
    parser.add_argument("--verbose", action="store_true", help="one line per episode")
    args = parser.parse_args(argv)
    env = PushTTaskEnv(get_task("pusht"))
    expert = PushTExpert(env, np.random.default_rng(args.rng_seed))
    results = []
    for seed in parse_seeds(args.seeds):
        results.append(run_episode(env, expert, seed))
        if args.verbose:
            r = results[-1]
            print(f"seed {r.seed}: success {r.success} steps {r.steps} "
                  f"coverage {r.max_coverage:.3f} {r.seconds:.2f}s (CPU {r.cpu_seconds:.2f}s)",
                  flush=True)
    print(summarize(results))
    env.close()


if __name__ == "__main__":
    main()

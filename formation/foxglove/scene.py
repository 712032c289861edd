"""The 3-D scene of a team in Foxglove's messages: bodies, estimates, the desired formation, links.

Floor 5 (the application), second rank of ``formation/``: positions in,
``foxglove.SceneUpdate`` out (:class:`Scene`), for the export and the live
view alike; sizes and colours of what is drawn (:mod:`formation.foxglove.export`
describes the channels and the frame).
"""

from __future__ import annotations

import colorsys
import math
from collections.abc import Sequence

import numpy as np
from foxglove.messages import (
    ArrowPrimitive,
    Color,
    CylinderPrimitive,
    KeyValuePair,
    LinePrimitive,
    LinePrimitiveLineType,
    Point3,
    Pose,
    Quaternion,
    SceneEntity,
    SceneEntityDeletion,
    SceneEntityDeletionType,
    SceneUpdate,
    SpherePrimitive,
    TextPrimitive,
    Timestamp,
    Vector3,
)

from experiment.scenario import Scenario
from formation.foxglove.channels import FRAME
from formation.results.trace import Trace
from topology.schedule import LinkState
from world.motion import ROBOT_RADIUS_M

__all__ = ["LINK_COLOURS", "PLANAR_Z", "Scene", "desired_positions", "link_states", "robot_colour"]

#: The ring drawn around an isolated or excluded robot's body (r, g, b, a).
FLAG_COLOUR = (0.95, 0.1, 0.1, 0.45)
FLAG_RING_SCALE = 1.8
ROBOT_DIAMETER_M = 2 * ROBOT_RADIUS_M  # 0.12 m
BODY_HEIGHT_M = 0.06
#: z of everything drawn for a planar (n <= 2) scenario [m]: bodies stand on z = 0.
PLANAR_Z = BODY_HEIGHT_M / 2
ESTIMATE_DIAMETER_M = 0.08
TEXT_HEIGHT_M = 0.12  # the id label floats this far above a body's centre
HEADING_SHAFT_M = 0.07  # a unicycle's heading arrow, from its centre (with a 3 cm head: 10 cm long)

#: ``/links`` colours (r, g, b, a) by link state (:func:`link_states`).
LINK_COLOURS: dict[str, tuple[float, float, float, float]] = {
    "up": (0.2, 0.8, 0.2, 1.0),
    "dropped": (0.9, 0.1, 0.1, 1.0),
    "lossy": (1.0, 0.85, 0.0, 1.0),
    "delayed": (0.2, 0.45, 1.0, 1.0),
    "down": (0.55, 0.55, 0.55, 1.0),
}
LINK_PIXELS = 3.0
PATH_PIXELS = 2.0
SPOKE_PIXELS = 1.0

# matplotlib's tab10, so the picture and Foxglove agree with formation/results/figures.py's colours.
_TAB10 = ("#1f77b4", "#ff7f0e", "#2ca02c", "#d62728", "#9467bd", "#8c564b", "#e377c2", "#7f7f7f",
          "#bcbd22", "#17becf")

_IDENTITY = Quaternion(x=0.0, y=0.0, z=0.0, w=1.0)


def robot_colour(i: int, n_agents: int) -> tuple[float, float, float]:
    """Robot ``i``'s colour (1-based), (r, g, b) in [0, 1]: tab10 up to 10 robots, evenly spaced hues beyond."""
    if n_agents <= len(_TAB10):
        h = _TAB10[(i - 1) % len(_TAB10)]
        return (int(h[1:3], 16) / 255, int(h[3:5], 16) / 255, int(h[5:7], 16) / 255)
    return colorsys.hsv_to_rgb((i - 1) / n_agents, 0.75, 0.95)


def link_states(state: LinkState) -> dict[tuple[int, int], str]:
    """The state of every link of the graph in force, as ``/links`` colours it.

    Keys are ``(a, b)`` with ``a < b`` (a directed graph's two directions are
    one line); values are, first match wins: ``"down"`` (a robot of the link
    is down), ``"dropped"``, ``"lossy"`` (loss p > 0), ``"delayed"``, ``"up"``.
    """
    out: dict[tuple[int, int], str] = {}
    for e in state.graph.edges:
        a, b = (int(e[0]), int(e[1])) if e[0] < e[1] else (int(e[1]), int(e[0]))
        if a in state.down or b in state.down:
            what = "down"
        elif (a, b) in state.dropped:
            what = "dropped"
        elif state.loss_p(a, b) > 0:
            what = "lossy"
        elif max(state.delay(a, b), state.delay(b, a)) > 0:
            what = "delayed"
        else:
            what = "up"
        out[(a, b)] = what
    return out


def _xyz(p: np.ndarray, lift: float) -> np.ndarray:
    """(..., n) positions as (..., 3) scene points (module docstring, Frames)."""
    out = np.zeros((*p.shape[:-1], 3))
    d = min(p.shape[-1], 3)
    out[..., :d] = p[..., :d]
    out[..., 2] += lift
    return out


def _vec(p: np.ndarray) -> Vector3:
    return Vector3(x=float(p[0]), y=float(p[1]), z=float(p[2]))


def _point(p: np.ndarray) -> Point3:
    return Point3(x=float(p[0]), y=float(p[1]), z=float(p[2]))


def _pose(p: np.ndarray) -> Pose:
    return Pose(position=_vec(p), orientation=_IDENTITY)


def _pose_at(x: float, y: float, z: float) -> Pose:
    return Pose(position=Vector3(x=x, y=y, z=z), orientation=_IDENTITY)


def _color(rgb: Sequence[float], a: float) -> Color:
    return Color(r=float(rgb[0]), g=float(rgb[1]), b=float(rgb[2]), a=float(a))


def desired_positions(trace: Trace) -> np.ndarray:
    """(K+1, N, n): the desired place of every robot, sigma1_d plus the mean-free offsets of sigma2_d."""
    return trace.desired_positions()


class Scene:
    """Builds the SceneUpdates of one team (positions in, foxglove messages out): the export's and the live view's.

    Built for speed (the live view calls it rate_hz times a second): finiteness is checked once per
    message with numpy, coordinates are converted to floats once (``tolist``), and what does not
    change between messages (sizes, colours, ids, metadata) is made once here.
    """

    def __init__(self, scenario: Scenario, dim: int) -> None:
        self.n = scenario.n_agents
        self.dim = int(dim)
        self.lift = PLANAR_Z if self.dim <= 2 else 0.0
        self.rgb = [robot_colour(i, self.n) for i in range(1, self.n + 1)]
        self.body_colour = [_color(c, 0.9) for c in self.rgb]
        self.faint_body_colour = [_color(c, 0.3) for c in self.rgb]
        self.estimate_colour = [_color(c, 0.55) for c in self.rgb]
        self.desired_colour = [_color(c, 0.2) for c in self.rgb]
        self.text_colour = _color((1.0, 1.0, 1.0), 1.0)
        self.link_colour = {k: _color(v[:3], v[3]) for k, v in LINK_COLOURS.items()}
        d, e = ROBOT_DIAMETER_M, ESTIMATE_DIAMETER_M
        self._body_size = Vector3(x=d, y=d, z=d) if self.dim >= 3 else Vector3(x=d, y=d, z=BODY_HEIGHT_M)
        self._place_size = Vector3(x=d, y=d, z=d)
        self._estimate_size = Vector3(x=e, y=e, z=e)
        self._robot_ids = [f"robot-{i}" for i in range(1, self.n + 1)]
        self._estimate_ids = [f"estimate-{j}" for j in range(1, self.n + 1)]
        self._robot_meta = [KeyValuePair(key="robot", value=str(i)) for i in range(1, self.n + 1)]
        self._estimate_meta = [KeyValuePair(key="of_robot", value=str(j)) for j in range(1, self.n + 1)]
        self._down_meta = {True: KeyValuePair(key="down", value="true"), False: KeyValuePair(key="down", value="false")}
        self._origin = _pose(np.zeros(3))
        self._ring_size = Vector3(x=FLAG_RING_SCALE * d, y=FLAG_RING_SCALE * d, z=0.1 * BODY_HEIGHT_M)
        self._flag_colour = _color(FLAG_COLOUR[:3], FLAG_COLOUR[3])

    def points(self, p: np.ndarray) -> np.ndarray:
        return _xyz(np.asarray(p, dtype=np.float64), self.lift)

    def _rows(self, p: np.ndarray) -> tuple[list[list[float]], list[bool]]:
        """The scene points of (N, n) positions as float triples, and which are finite."""
        pts = self.points(p)
        return pts.tolist(), np.isfinite(pts).all(axis=1).tolist()

    def robots(self, x: np.ndarray, down: frozenset[int], stamp: Timestamp,
               theta: np.ndarray | None = None, flags: dict[int, str] | None = None) -> SceneUpdate:
        """The bodies at ``x`` (N, n); with ``theta`` (N,) headings [rad] (unicycles), each gets an arrow;
        a robot in ``flags`` (fault detection: "isolated" or "excluded") gets a red ring and its label says so."""
        rows, ok = self._rows(x)
        heads = None if theta is None or self.dim != 2 else np.asarray(theta, dtype=np.float64).tolist()
        entities, deletions = [], []
        for i in range(1, self.n + 1):
            eid = self._robot_ids[i - 1]
            if not ok[i - 1]:
                deletions.append(SceneEntityDeletion(timestamp=stamp, type=SceneEntityDeletionType.MatchingId,
                                                     id=eid))
                continue
            px, py, pz = rows[i - 1]
            is_down = i in down
            flag = flags.get(i) if flags else None
            text = f"{i} down" if is_down else str(i)
            if flag is not None:
                text += f" {flag}"
            label = TextPrimitive(pose=_pose_at(px, py, pz + TEXT_HEIGHT_M), billboard=True,
                                  font_size=14.0, scale_invariant=True, color=self.text_colour, text=text)
            colour = self.faint_body_colour[i - 1] if is_down else self.body_colour[i - 1]
            pose = _pose_at(px, py, pz)
            # A body is a sphere in 3-D, a cylinder standing on the ground in the plane (None: no such primitive).
            spheres: list[SpherePrimitive] | None = None
            cylinders: list[CylinderPrimitive] | None = None
            arrows: list[ArrowPrimitive] | None = None
            if self.dim >= 3:
                spheres = [SpherePrimitive(pose=pose, size=self._body_size, color=colour)]
            else:
                cylinders = [CylinderPrimitive(pose=pose, size=self._body_size, bottom_scale=1.0, top_scale=1.0,
                                               color=colour)]
            if flag is not None:
                ring = CylinderPrimitive(pose=_pose_at(px, py, pz - 0.45 * BODY_HEIGHT_M), size=self._ring_size,
                                         bottom_scale=1.0, top_scale=1.0, color=self._flag_colour)
                cylinders = [*(cylinders or []), ring]
            if heads is not None and math.isfinite(heads[i - 1]):
                h = 0.5 * heads[i - 1]  # the heading as a rotation about z: the arrow's +x points along it
                arrows = [ArrowPrimitive(
                    pose=Pose(position=Vector3(x=px, y=py, z=pz + 0.5 * BODY_HEIGHT_M),
                              orientation=Quaternion(x=0.0, y=0.0, z=math.sin(h), w=math.cos(h))),
                    shaft_length=HEADING_SHAFT_M, shaft_diameter=0.012, head_length=0.03, head_diameter=0.03,
                    color=self.text_colour)]
            entities.append(SceneEntity(timestamp=stamp, frame_id=FRAME, id=eid, texts=[label],
                                        metadata=[self._robot_meta[i - 1], self._down_meta[is_down]],
                                        spheres=spheres, cylinders=cylinders, arrows=arrows))
        return SceneUpdate(deletions=deletions, entities=entities)

    def estimate(self, xhat_i: np.ndarray | None, stamp: Timestamp) -> SceneUpdate:
        """One robot's estimate of everyone (N, n); None or all NaN: delete every marker."""
        if xhat_i is None or not np.any(np.isfinite(xhat_i)):
            return SceneUpdate(deletions=[SceneEntityDeletion(timestamp=stamp, type=SceneEntityDeletionType.All)])
        rows, ok = self._rows(xhat_i)
        entities, deletions = [], []
        for j in range(self.n):
            eid = self._estimate_ids[j]
            if not ok[j]:
                deletions.append(SceneEntityDeletion(timestamp=stamp, type=SceneEntityDeletionType.MatchingId,
                                                     id=eid))
                continue
            px, py, pz = rows[j]
            sphere = SpherePrimitive(pose=_pose_at(px, py, pz), size=self._estimate_size,
                                     color=self.estimate_colour[j])
            entities.append(SceneEntity(timestamp=stamp, frame_id=FRAME, id=eid, spheres=[sphere],
                                        metadata=[self._estimate_meta[j]]))
        return SceneUpdate(deletions=deletions, entities=entities)

    def path(self, sigma1: np.ndarray, stamp: Timestamp) -> SceneEntity:
        pts = self.points(sigma1)
        pts = pts[np.all(np.isfinite(pts), axis=1)]
        line = LinePrimitive(type=LinePrimitiveLineType.LineStrip, pose=self._origin,
                             thickness=PATH_PIXELS, scale_invariant=True,
                             points=[Point3(x=px, y=py, z=pz) for px, py, pz in pts.tolist()],
                             color=_color((1.0, 1.0, 1.0), 0.6))
        return SceneEntity(timestamp=stamp, frame_id=FRAME, id="centroid-path", lines=[line])

    def formation(self, sigma1: np.ndarray, places: np.ndarray, stamp: Timestamp) -> list[SceneEntity]:
        """Entities ``centroid`` (the desired centroid now) and ``formation`` (desired places, spokes)."""
        c = self.points(sigma1)
        rows, ok = self._rows(places)
        out = []
        centre_ok = bool(np.all(np.isfinite(c)))
        if centre_ok:
            dot = SpherePrimitive(pose=_pose(c), size=Vector3(x=0.04, y=0.04, z=0.04),
                                  color=_color((1.0, 1.0, 1.0), 0.9))
            out.append(SceneEntity(timestamp=stamp, frame_id=FRAME, id="centroid", spheres=[dot]))
        centre = _point(c) if centre_ok else None
        spheres, spokes = [], []
        for i in range(self.n):
            if not ok[i]:
                continue
            px, py, pz = rows[i]
            spheres.append(SpherePrimitive(pose=_pose_at(px, py, pz), size=self._place_size,
                                           color=self.desired_colour[i]))
            if centre is not None:
                spokes += [centre, Point3(x=px, y=py, z=pz)]
        lines = [LinePrimitive(type=LinePrimitiveLineType.LineList, pose=self._origin,
                               thickness=SPOKE_PIXELS, scale_invariant=True, points=spokes,
                               color=_color((1.0, 1.0, 1.0), 0.5))] if spokes else []
        out.append(SceneEntity(timestamp=stamp, frame_id=FRAME, id="formation", spheres=spheres, lines=lines))
        return out

    def desired(self, sigma1: np.ndarray, places: np.ndarray, stamp: Timestamp,
                path: np.ndarray | None = None) -> SceneUpdate:
        """A ``/desired`` message; with ``path`` (the centroid path's points, (S, n)), entity ``centroid-path`` too."""
        entities = self.formation(sigma1, places, stamp)
        if path is not None:
            entities.insert(0, self.path(path, stamp))
        return SceneUpdate(entities=entities)

    def links(self, x: np.ndarray, state: LinkState, stamp: Timestamp) -> SceneUpdate:
        rows, ok = self._rows(x)
        points = [Point3(x=px, y=py, z=pz) for px, py, pz in rows]
        by_state: dict[str, list[Point3]] = {}
        meta = []
        for (a, b), what in sorted(link_states(state).items()):
            meta.append(KeyValuePair(key=f"{a}-{b}", value=what))
            if ok[a - 1] and ok[b - 1]:
                by_state.setdefault(what, []).extend([points[a - 1], points[b - 1]])
        lines = [LinePrimitive(type=LinePrimitiveLineType.LineList, pose=self._origin,
                               thickness=LINK_PIXELS, scale_invariant=True, points=pts_,
                               color=self.link_colour[what])
                 for what, pts_ in by_state.items()]
        return SceneUpdate(entities=[SceneEntity(timestamp=stamp, frame_id=FRAME, id="links", lines=lines,
                                                 metadata=meta)])

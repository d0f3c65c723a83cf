"""Ego-object interactions of METRICS.md: at-fault collisions and time to collision (TTC).

Vectorised over a batch of drives (or of candidate trajectories): the ego is (B, T), objects
(B, N, T), or (1, N, T) when every row of the batch shares them (the scorer's candidates).
The (b, n, t) pairs are cut before any exact test:
1. `candidate_pairs`, the one full-size pass (float32): centres within the two bounding radii
   plus what both can travel in the TTC horizon;
2. collisions keep pairs within the bounding circles, then run the separating-axis test;
   TTC keeps pairs whose circles meet in the horizon under constant velocity and that are
   relevant, then solves the first overlap time exactly (`geometry.first_overlap_time`).

Follows the nuPlan devkit's ``no_ego_at_fault_collisions.py`` and
``time_to_collision_within_bound.py`` (thresholds of its latest version: 0.05 m/s, 30/150
deg). Whether the ego is "in multiple lanes or off the lanes" and "in an intersection" at a
step comes from a ``LaneContext`` callback, so that a caller can run those map queries only
for the steps that need them. TTC solves the first overlapping projection step exactly
instead of stepping the boxes (the same steps; `geometry.first_overlap_time`).
"""

from __future__ import annotations

import dataclasses
import enum
import functools
from typing import Callable

import numpy as np

from r2lpl.sim import contact_kernels, geometry, types

STOPPED_EGO_SPEED_MPS = 0.05  # [m/s] ego at or below: stopped-ego collision
STOPPED_TRACK_SPEED_MPS = 0.05  # [m/s] object at or below (or a static type): stopped-track
BEHIND_ANGLE_RAD = np.deg2rad(150.0)  # object centre further than this from the ego heading: behind
AHEAD_ANGLE_RAD = np.deg2rad(30.0)  # object centre within this of the ego heading: ahead (TTC)
TTC_STEP_S = 0.1  # [s] projection step
TTC_NUM_STEPS = 29  # projections at 0.1 ... 2.9 s (the devkit's arange(0.1, 3.0, 0.1))
TTC_HORIZON_S = TTC_STEP_S * TTC_NUM_STEPS
TTC_STOPPED_SPEED_MPS = 5e-3  # [m/s] ego at or below: no TTC (infinite)
LEAST_MIN_TTC_S = 0.95  # [s] TTC must stay above this at every step
# At-fault collisions tolerated per object group (devkit defaults); the score is
# prod over groups of max(0, 1 - count / (tolerated + 1)).
TOLERATED_AT_FAULT = {"vru": 0, "vehicle": 0, "object": 1}
_VRU = (types.ObjectCategory.PEDESTRIAN, types.ObjectCategory.BICYCLE)
_BROAD_MARGIN_M = 0.5  # [m] covers the float32 rounding of the broad phase


class CollisionType(enum.IntEnum):
    """The devkit's collision classes, tested in this order (METRICS.md)."""

    STOPPED_EGO = 0
    STOPPED_TRACK = 1
    ACTIVE_FRONT = 2
    ACTIVE_REAR = 3
    ACTIVE_LATERAL = 4


NO_COLLISION = -1

# (b, t) index arrays -> ((P,) ego not within one lane or linked lanes, i.e. in multiple lanes
# or off the lanes; (P,) ego rear axle in an intersection).
LaneContext = Callable[[np.ndarray, np.ndarray], tuple[np.ndarray, np.ndarray]]


@dataclasses.dataclass(frozen=True)
class EgoBoxes:
    """The ego per step, shape (B, T): box centre, heading, size, longitudinal speed, valid."""

    x: np.ndarray
    y: np.ndarray
    heading: np.ndarray
    length: np.ndarray
    width: np.ndarray
    speed: np.ndarray  # [m/s] rear-axle speed (the devkit's dynamic_car_state.speed)
    valid: np.ndarray

    def __post_init__(self) -> None:  # flat gathers need C order (no copy when already so)
        for f in dataclasses.fields(self):
            object.__setattr__(self, f.name, np.ascontiguousarray(getattr(self, f.name)))

    @functools.cached_property
    def radius(self) -> np.ndarray:
        """(B, T) bounding radius [m]."""
        return geometry.bounding_radius(self.length, self.width)

    @functools.cached_property
    def trig(self) -> tuple[np.ndarray, np.ndarray]:
        """(B, T) cos and sin of the heading."""
        return np.cos(self.heading), np.sin(self.heading)


@dataclasses.dataclass(frozen=True)
class ObjectBoxes:
    """Other objects, shape (B, N, T) or (1, N, T) shared by every row; ``category`` (B|1, N)."""

    x: np.ndarray
    y: np.ndarray
    heading: np.ndarray
    length: np.ndarray
    width: np.ndarray
    vx: np.ndarray  # [m/s] centre velocity, map frame
    vy: np.ndarray
    valid: np.ndarray
    category: np.ndarray  # (B|1, N) ObjectCategory

    @classmethod
    def from_trajectory(cls, tr: types.Trajectory, categories: np.ndarray) -> "ObjectBoxes":
        """From tracks (B|1, N, T); EGO-category rows (the ego slot) are marked invalid."""
        categories = np.asarray(categories)
        valid = tr.valid & (categories != types.ObjectCategory.EGO)[..., None]
        return cls(tr.x, tr.y, tr.heading, tr.length, tr.width, tr.vx, tr.vy, valid, categories)

    def __post_init__(self) -> None:  # flat gathers need C order (no copy when already so)
        for f in dataclasses.fields(self):
            object.__setattr__(self, f.name, np.ascontiguousarray(getattr(self, f.name)))

    @functools.cached_property
    def static(self) -> np.ndarray:
        """(B|1, N) static types: never moving agents (speed 0 for classification and TTC)."""
        return np.isin(self.category, types.STATIC_CATEGORIES)

    def speed_at(self, p: "Pairs") -> np.ndarray:
        """Speed magnitude [m/s] at the pairs' (row, object, step); 0 for static types."""
        vx, vy = p.obj(self, "vx", "vy")
        return np.where(self.static.reshape(-1)[p.on], 0.0, np.hypot(vx, vy))

    @functools.cached_property
    def max_speed(self) -> np.ndarray:
        """(B|1, N) an upper bound of each object's speed over the steps [m/s]."""
        bound = [np.abs(a).max(-1, where=self.valid, initial=0.0) for a in (self.vx, self.vy)]  # valid steps only
        return np.where(self.static, 0.0, np.hypot(*bound))

    @functools.cached_property
    def trig(self) -> tuple[np.ndarray, np.ndarray]:
        """(B|1, N, T) cos and sin of the heading."""
        return np.cos(self.heading), np.sin(self.heading)

    @functools.cached_property
    def max_radius(self) -> np.ndarray:
        """(B|1, N) the largest bounding radius over the steps [m]."""
        return geometry.bounding_radius(self.length.max(-1, where=self.valid, initial=0.0),
                                        self.width.max(-1, where=self.valid, initial=0.0))


@dataclasses.dataclass(frozen=True)
class Collisions:
    """Each (row, object) pair's first contact, classified; plus per-step summaries."""

    b: np.ndarray  # (K,) batch row
    n: np.ndarray  # (K,) object
    t: np.ndarray  # (K,) step of first contact
    kind: np.ndarray  # (K,) CollisionType
    at_fault: np.ndarray  # (K,) bool
    category: np.ndarray  # (K,) ObjectCategory of the object
    first_contact: np.ndarray  # (B, N) step of first contact, T where none
    overlap: np.ndarray  # (B, T) the ego box overlaps some object at that step


@dataclasses.dataclass(frozen=True)
class Pairs:
    """Ego-object pairs (b, n, t), sorted, with exact centre offsets object - ego [m].

    Held as flat indices into the (B, N, T) pair grid (``flat``), the (B, T) ego arrays
    (``ef``) and the (B|1, N, T) object arrays (``of``), so that every gather is one take.
    """

    flat: np.ndarray
    ef: np.ndarray
    of: np.ndarray
    dx: np.ndarray
    dy: np.ndarray
    num_obj: int
    num_steps: int

    def select(self, sel: np.ndarray) -> "Pairs":
        return Pairs(self.flat[sel], self.ef[sel], self.of[sel], self.dx[sel], self.dy[sel],
                     self.num_obj, self.num_steps)

    @property
    def b(self) -> np.ndarray:
        return self.ef // self.num_steps

    @property
    def t(self) -> np.ndarray:
        return self.ef % self.num_steps

    @property
    def n(self) -> np.ndarray:
        return (self.flat // self.num_steps) % self.num_obj

    @property
    def on(self) -> np.ndarray:
        """Flat index into (B|1, N) per-object arrays."""
        return self.of // self.num_steps

    def ego(self, ego: EgoBoxes, *names: str) -> list[np.ndarray]:
        return [getattr(ego, k).reshape(-1)[self.ef] for k in names]

    def obj(self, obj: ObjectBoxes, *names: str) -> list[np.ndarray]:
        return [getattr(obj, k).reshape(-1)[self.of] for k in names]


def candidate_pairs(ego: EgoBoxes, obj: ObjectBoxes, horizon_s: float, swept: bool = False,
                    compiled: bool = True) -> Pairs:
    """Broad phase over (B, N, T) at valid steps of both, in float32.

    Default: centres within (on each axis) the two bounding radii plus what both can travel in
    horizon_s. ``swept``: the box of the relative displacement over [0, horizon_s], with both
    moving along their headings at their speeds (the TTC projection), within the two radii on
    each axis: tighter, and cheap when the objects are shared (B|1 = 1), as for the scorer.
    Both keep every pair that can touch now or in a TTC projection up to horizon_s. ``compiled``
    (swept only): the (B, N, T) passes in one loop (`contact_kernels.swept_broad_phase`, the
    same float32 arithmetic: the same pairs); False: the array code.
    """
    num_rows, num_steps = ego.x.shape
    num_obj = obj.x.shape[1]
    keep = obj.valid & ego.valid[:, None]
    if not swept:
        ego_reach = (ego.radius + horizon_s * np.abs(ego.speed) + _BROAD_MARGIN_M).astype(np.float32)  # (B, T)
        obj_reach = (obj.max_radius + horizon_s * obj.max_speed).astype(np.float32)  # (B|1, N)
        reach = ego_reach[:, None, :] + obj_reach[:, :, None]  # (B, N, T)
        d = np.subtract(obj.x, ego.x[:, None], dtype=np.float32)
        keep &= np.abs(d, out=d) <= reach
        np.subtract(obj.y, ego.y[:, None], dtype=np.float32, out=d)
        keep &= np.abs(d, out=d) <= reach
    else:
        # Per axis, the offset moves from d to d + tr (tr: relative travel in the horizon); the
        # interval meets [-R, R] iff |2 d + tr| <= 2 R + |tr|, and 2 d + tr splits into an
        # object part and an ego part: 6 passes per axis over (B, N, T).
        f32 = np.float32
        travel = np.hypot(obj.vx, obj.vy).astype(f32)  # (B|1, N, T) object travel in the horizon
        travel *= f32(horizon_s) * ~obj.static[..., None]
        heading = obj.heading.astype(f32)
        ego_travel = (np.abs(ego.speed) * horizon_s).astype(f32)
        parts = []  # per axis: object and ego travel, 2 x position + travel of each
        for pos_o, pos_e, trig in ((obj.x, ego.x, np.cos), (obj.y, ego.y, np.sin)):
            obj_tr = trig(heading)
            obj_tr *= travel
            ego_tr = ego_travel * trig(ego.heading).astype(f32)  # (B, T)
            parts.append((obj_tr, ego_tr, (2.0 * pos_o).astype(f32) + obj_tr, (2.0 * pos_e).astype(f32) + ego_tr))
        ego_two_r, obj_two_r = (2.0 * (ego.radius + _BROAD_MARGIN_M)).astype(f32), (2.0 * obj.max_radius).astype(f32)
        if compiled:  # the (B, N, T) passes in one loop
            (otx, etx, opx, epx), (oty, ety, opy, epy) = parts
            keep = np.empty((num_rows, num_obj, num_steps), bool)
            contact_kernels.swept_broad_phase(ego.valid, ego_two_r, etx, ety, epx, epy,
                                              obj.valid, obj_two_r, otx, oty, opx, opy, keep)
        else:
            two_r = ego_two_r[:, None, :] + obj_two_r[:, :, None]  # (B, N, T)
            for obj_tr, ego_tr, obj_pos2, ego_pos2 in parts:
                tr = np.subtract(obj_tr, ego_tr[:, None])  # (B, N, T)
                np.abs(tr, out=tr)
                tr += two_r
                mid = np.subtract(obj_pos2, ego_pos2[:, None])
                keep &= np.abs(mid, out=mid) <= tr
    flat = np.flatnonzero(keep)  # sorted by (b, n, t)
    per_row = num_obj * num_steps
    ef = (flat // per_row) * num_steps + flat % num_steps
    of = flat if obj.x.shape[0] > 1 else flat % per_row
    dx = obj.x.reshape(-1)[of] - ego.x.reshape(-1)[ef]
    dy = obj.y.reshape(-1)[of] - ego.y.reshape(-1)[ef]
    return Pairs(flat, ef, of, dx, dy, num_obj, num_steps)


def _angle_from_rear_axle(p: Pairs, heading: np.ndarray) -> np.ndarray:
    """Angle [rad] between the ego heading and the direction rear axle -> object centre
    (the devkit's is_agent_ahead / is_agent_behind test)."""
    r = types.EGO.rear_axle_to_center_m
    return geometry.relative_angle(-r * np.cos(heading), -r * np.sin(heading), heading, p.dx, p.dy)


def classify_collisions(p: Pairs, ego_speed, ego_heading, ego_length, ego_width,
                        obj_speed, obj_heading, obj_length, obj_width) -> np.ndarray:
    """CollisionType of each contact (METRICS.md order; devkit ``_get_collision_type``).

    stopped-ego: ego speed <= 0.05; stopped-track: object static or speed <= 0.05;
    active-rear: object centre > 150 deg from the ego heading, seen from the rear axle;
    active-front: the ego's front edge touches the object; else active-lateral.
    """
    angle = _angle_from_rear_axle(p, ego_heading)
    ch, sh = np.cos(ego_heading), np.sin(ego_heading)
    hl, hw = 0.5 * ego_length, 0.5 * ego_width
    front = geometry.segment_intersects_box(  # ego centre at the origin: front-left -> front-right
        hl * ch - hw * sh, hl * sh + hw * ch, hl * ch + hw * sh, hl * sh - hw * ch,
        p.dx, p.dy, obj_heading, obj_length, obj_width)
    kind = np.full(len(angle), CollisionType.ACTIVE_LATERAL, dtype=np.int8)
    kind[front] = CollisionType.ACTIVE_FRONT
    kind[angle > BEHIND_ANGLE_RAD] = CollisionType.ACTIVE_REAR
    kind[obj_speed <= STOPPED_TRACK_SPEED_MPS] = CollisionType.STOPPED_TRACK  # static: speed 0
    kind[np.abs(ego_speed) <= STOPPED_EGO_SPEED_MPS] = CollisionType.STOPPED_EGO
    return kind


def find_collisions(ego: EgoBoxes, obj: ObjectBoxes, context: LaneContext,
                    pairs: Pairs | None = None, compiled: bool = True) -> Collisions:
    """Every ego-object box intersection; each object counts once, at its first contact.

    METRICS.md no_ego_at_fault_collisions. At fault: active-front, stopped-track, and
    active-lateral while the ego is in multiple lanes or off the lanes. ``pairs`` from
    `candidate_pairs` with any horizon (reused from TTC), computed here when None. ``compiled``:
    the circle and box tests in one loop (`contact_kernels.boxes_in_contact`, the same
    arithmetic: the same contacts); False: the array code.
    """
    pairs = pairs if pairs is not None else candidate_pairs(ego, obj, 0.0)
    num_rows, num_steps = ego.x.shape
    num_obj = obj.x.shape[1]
    if compiled:
        inside = np.empty(len(pairs.ef), bool)
        contact_kernels.boxes_in_contact(pairs.ef, pairs.of, pairs.on, pairs.dx, pairs.dy, *_flat(ego, "radius"),
                                         *(a.reshape(-1) for a in ego.trig), *_flat(ego, "length", "width"),
                                         *_flat(obj, "max_radius"), *(a.reshape(-1) for a in obj.trig),
                                         *_flat(obj, "length", "width"), geometry.TOUCH_TOL_M, inside)
        contact = pairs.select(np.flatnonzero(inside))
    else:
        radius = ego.radius.reshape(-1)[pairs.ef] + obj.max_radius.reshape(-1)[pairs.on]
        near = pairs.select(np.flatnonzero(geometry.circles_overlap(pairs.dx, pairs.dy, radius)))
        eh, el, ew = near.ego(ego, "heading", "length", "width")
        oh, ol, ow = near.obj(obj, "heading", "length", "width")
        contact = near.select(np.flatnonzero(geometry.boxes_overlap(0.0, 0.0, eh, el, ew,
                                                                    near.dx, near.dy, oh, ol, ow)))
    overlap = np.zeros(num_rows * num_steps, dtype=bool)
    overlap[contact.ef] = True
    _, first = np.unique(contact.flat // num_steps, return_index=True)  # per (b, n); sorted: min t
    new = contact.select(first)
    kind = classify_collisions(new, *new.ego(ego, "speed", "heading", "length", "width"),
                               obj.speed_at(new), *new.obj(obj, "heading", "length", "width"))
    at_fault = np.isin(kind, (CollisionType.ACTIVE_FRONT, CollisionType.STOPPED_TRACK))
    lateral = np.flatnonzero(kind == CollisionType.ACTIVE_LATERAL)
    if len(lateral):
        off_lanes, _ = context(new.b[lateral], new.t[lateral])
        at_fault[lateral] = off_lanes
    first_contact = np.full(num_rows * num_obj, num_steps, dtype=np.int64)
    first_contact[new.flat // num_steps] = new.t
    return Collisions(new.b, new.n, new.t, kind, at_fault, obj.category.reshape(-1)[new.on],
                      first_contact.reshape(num_rows, num_obj), overlap.reshape(num_rows, num_steps))


def at_fault_collision_score(col: Collisions, num_rows: int) -> np.ndarray:
    """(B,) METRICS.md no_ego_at_fault_collisions: 1 if no at-fault collision; else one with a
    vehicle, pedestrian or bicycle gives 0, static objects 0.5 for one and 0 for two or more."""
    score = np.ones(num_rows)
    b, cat = col.b[col.at_fault], col.category[col.at_fault]
    groups = {"vru": np.isin(cat, _VRU), "vehicle": cat == types.ObjectCategory.VEHICLE}
    groups["object"] = ~(groups["vru"] | groups["vehicle"])
    for name, member in groups.items():
        count = np.bincount(b[member], minlength=num_rows)
        score *= np.maximum(0.0, 1.0 - count / (TOLERATED_AT_FAULT[name] + 1))
    return score


def step_collision_signals(col: Collisions, shape: tuple[int, int]
                           ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(B, T) flags of new at-fault collisions, (B, T) int8 type of the step's new collision
    and (B, T) int8 `types.ObjectCategory` of the object it is with (an at-fault one where
    there are several; NO_COLLISION where none)."""
    kind = np.full(shape, NO_COLLISION, dtype=np.int8)
    category = np.full(shape, NO_COLLISION, dtype=np.int8)
    order = np.argsort(col.at_fault, kind="stable")  # at-fault ones last, so they are written
    kind[col.b[order], col.t[order]] = col.kind[order]
    category[col.b[order], col.t[order]] = col.category[order]
    return at_fault_steps(col, shape), kind, category


def at_fault_steps(col: Collisions, shape: tuple[int, int]) -> np.ndarray:
    """(B, T) flags of the steps with a new at-fault collision."""
    at_fault = np.zeros(shape, dtype=bool)
    at_fault[col.b[col.at_fault], col.t[col.at_fault]] = True
    return at_fault


def time_to_collision(ego: EgoBoxes, obj: ObjectBoxes, col: Collisions, context: LaneContext,
                      pairs: Pairs | None = None, horizon_s: float = TTC_HORIZON_S, compiled: bool = True,
                      bound_s: float | None = None) -> np.ndarray:
    """(B, T) minimal TTC [s] per step (METRICS.md time_to_collision_within_bound).

    The ego box moves along its heading at its speed, objects along theirs at their speed, over
    0.1 ... 2.9 s; TTC is the first projection time at which they overlap. Objects count when
    their centre is within 30 deg of the ego heading (seen from the rear axle), or when the ego
    is in multiple lanes, off the lanes or in an intersection and the object is not behind
    (> 150 deg). Objects the ego has collided with (from that step on) are left out. TTC is 0
    at a step with a new at-fault collision, infinite when the ego speed is <= 0.005 m/s, when
    nothing is relevant, and on invalid steps. A shorter ``horizon_s`` (at least 0.95 s, as the
    scorer uses) projects no further: the score is the same, TTCs beyond it read infinite.
    ``compiled``: steps 1-3 per pair in one loop (`contact_kernels.ttc_hits`, the same
    arithmetic: the same TTCs); False: the array code. With ``bound_s`` (the scorer's 0.95 s) only
    the verdict `ttc_within_bound` at that bound is kept exact: rows that fail it already (a new
    at-fault collision, or a hit ahead at or below it) skip the map context of their hits beside
    the ego, so their TTC may read larger at some steps.
    """
    num_rows, num_steps = ego.x.shape
    ttc = np.full((num_rows, num_steps), np.inf)
    horizon_s = TTC_STEP_S * min(TTC_NUM_STEPS, int(np.floor(horizon_s / TTC_STEP_S + 1e-6)))
    pairs = pairs if pairs is not None else candidate_pairs(ego, obj, horizon_s)
    at_fault_step = at_fault_steps(col, (num_rows, num_steps))
    if compiled:
        return _compiled_ttc(ego, obj, col, context, pairs, horizon_s, ttc, at_fault_step, bound_s)
    keep = np.abs(ego.speed.reshape(-1)[pairs.ef]) > TTC_STOPPED_SPEED_MPS
    keep &= ~at_fault_step.reshape(-1)[pairs.ef]
    keep &= pairs.t < col.first_contact.reshape(-1)[pairs.flat // num_steps]
    p = pairs.select(np.flatnonzero(keep))

    # 1. not behind (cheap: dot products with the ego heading, from the rear axle)
    cos_h, sin_h = np.cos(ego.heading).reshape(-1)[p.ef], np.sin(ego.heading).reshape(-1)[p.ef]
    r = types.EGO.rear_axle_to_center_m
    rx, ry = p.dx + r * cos_h, p.dy + r * sin_h
    along, dist = rx * cos_h + ry * sin_h, np.hypot(rx, ry)
    front = np.flatnonzero(~(along < np.cos(BEHIND_ANGLE_RAD) * dist))  # devkit: angle > 150 deg is behind
    p, cos_h, sin_h, along, dist = p.select(front), cos_h[front], sin_h[front], along[front], dist[front]
    # 2. bounding circles meet within the horizon, under constant velocity along the headings
    (es,), (oh,) = p.ego(ego, "speed"), p.obj(obj, "heading")
    es, os_ = np.abs(es), obj.speed_at(p)
    vx = os_ * np.cos(oh) - es * cos_h
    vy = os_ * np.sin(oh) - es * sin_h
    tau = np.clip(-(p.dx * vx + p.dy * vy) / np.maximum(vx * vx + vy * vy, 1e-12), TTC_STEP_S, horizon_s)
    radius = ego.radius.reshape(-1)[p.ef] + obj.max_radius.reshape(-1)[p.on]
    meets = np.flatnonzero(geometry.circles_overlap(p.dx + vx * tau, p.dy + vy * tau, radius))
    p, vx, vy, oh, along, dist = p.select(meets), vx[meets], vy[meets], oh[meets], along[meets], dist[meets]
    # 3. exact first overlap, rounded up to the next projection step
    eh, el, ew = p.ego(ego, "heading", "length", "width")
    ol, ow = p.obj(obj, "length", "width")
    lo, hi = geometry.first_overlap_time(p.dx, p.dy, vx, vy, eh, el, ew, oh, ol, ow, TTC_STEP_S, horizon_s)
    k = np.ceil(np.minimum(lo, 2.0 * TTC_HORIZON_S) / TTC_STEP_S - 1e-6)
    hit = np.isfinite(lo) & (k * TTC_STEP_S <= hi + 1e-6)
    # 4. relevance of the hits: ahead (< 30 deg), or beside while the ego is off one lane or in
    #    an intersection (the map context is asked only here, for the few that matter)
    ahead = along > np.cos(AHEAD_ANGLE_RAD) * dist  # devkit: angle < 30 deg (a NaN angle is neither)
    hits = np.flatnonzero(hit)
    return _relevant_hits(ttc, p.select(hits), k[hits] * TTC_STEP_S, ahead[hits], context, at_fault_step, bound_s)


def _relevant_hits(ttc: np.ndarray, p: Pairs, value: np.ndarray, ahead: np.ndarray, context: LaneContext,
                   at_fault_step: np.ndarray, bound_s: float | None) -> np.ndarray:
    """`time_to_collision` step 4 on the pairs that hit (TTC ``value`` [s] each): those ahead
    count; those beside count where the map context says the ego is off one lane or in an
    intersection (with ``bound_s``, asked only for rows not failing the bound already). Writes the
    minimum per step into ttc, and 0 at steps with a new at-fault collision."""
    relevant = ahead.copy()
    side = np.flatnonzero(~ahead)
    if bound_s is not None and len(side):
        failing = at_fault_step.any(-1)
        failing[p.b[ahead & (value <= bound_s)]] = True
        side = side[~failing[p.b[side]]]
    if len(side):
        off_lanes, in_junction = context(p.b[side], p.t[side])
        relevant[side] = off_lanes | in_junction
    np.minimum.at(ttc.reshape(-1), p.ef[relevant], value[relevant])
    ttc[at_fault_step] = 0.0
    return ttc


def _compiled_ttc(ego: EgoBoxes, obj: ObjectBoxes, col: Collisions, context: LaneContext, pairs: Pairs,
                  horizon_s: float, ttc: np.ndarray, at_fault_step: np.ndarray, bound_s: float | None
                  ) -> np.ndarray:
    """`time_to_collision` with steps 1-3 and the ahead test in `contact_kernels.ttc_hits`, then
    step 4 (`_relevant_hits`) as the array code."""
    num = len(pairs.ef)
    index, value, ahead = np.empty(num, np.int64), np.empty(num), np.empty(num, bool)
    obj_speed = np.where(obj.static[..., None], 0.0, np.hypot(obj.vx, obj.vy)).reshape(-1)
    count = contact_kernels.ttc_hits(
        pairs.ef, pairs.of, pairs.on, pairs.flat, pairs.dx, pairs.dy, pairs.num_steps, *_flat(ego, "speed"),
        *(a.reshape(-1) for a in ego.trig), *_flat(ego, "radius", "length", "width"), at_fault_step.reshape(-1),
        col.first_contact.reshape(-1), obj_speed, *(a.reshape(-1) for a in obj.trig),
        *_flat(obj, "max_radius", "length", "width"), types.EGO.rear_axle_to_center_m, np.cos(BEHIND_ANGLE_RAD),
        np.cos(AHEAD_ANGLE_RAD), TTC_STOPPED_SPEED_MPS, TTC_STEP_S, horizon_s, 2.0 * TTC_HORIZON_S,
        geometry.TOUCH_TOL_M, index, value, ahead)
    return _relevant_hits(ttc, pairs.select(index[:count]), value[:count], ahead[:count], context, at_fault_step,
                          bound_s)


def _flat(boxes: EgoBoxes | ObjectBoxes, *names: str) -> list[np.ndarray]:
    return [getattr(boxes, k).reshape(-1) for k in names]


def ttc_within_bound(ttc: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """(B,) METRICS.md time_to_collision_within_bound: 1 iff TTC > 0.95 s at every valid step."""
    return np.all((ttc > LEAST_MIN_TTC_S) | ~valid, axis=-1).astype(np.float64)

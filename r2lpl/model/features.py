"""Scene features for the planner: one function from a sim Observation to ego-frame arrays.

`build_features(obs, cfg)` serves pretraining samples, retrieval samples and closed-loop
inference alike (METHOD.md §2 scene encoder inputs). Everything is expressed relative to the
ego rear-axle pose ``obs.ego_state[:, :3]`` (x forward, y left), so the features do not change
under a rigid transform of the whole scene. Units stay physical (m, m/s, rad via cos/sin); the
model scales them.

Axis names: B scenes, T history frames (oldest first, last = now), A agents, L lane pieces,
P points per piece, S static objects.
"""

from __future__ import annotations

import dataclasses
import weakref
from typing import Any

import numpy as np
import scipy.spatial

from r2lpl.sim import controller as controller_lib
from r2lpl.sim import geometry
from r2lpl.sim import maps as maps_lib
from r2lpl.sim import metric_maps
from r2lpl.sim import planners as planners_lib
from r2lpl.sim import types

StateIndex = controller_lib.StateIndex
MOTION_DIM = 6  # per history frame: x, y [m], cos, sin of heading, vx, vy [m/s], all ego frame
LANE_POINT_DIM = 4  # per lane point: x, y [m], cos, sin of the lane direction
STATIC_DIM = 4  # x, y [m], cos, sin of heading
EGO_DYNAMICS_DIM = 3  # speed [m/s], acceleration [m/s^2], steering angle [rad]
# Type ids: agents are VEHICLE / PEDESTRIAN / BICYCLE, statics the four static categories.
AGENT_TYPES = (types.ObjectCategory.VEHICLE, types.ObjectCategory.PEDESTRIAN,
               types.ObjectCategory.BICYCLE)
STATIC_TYPES = tuple(types.ObjectCategory(c) for c in types.STATIC_CATEGORIES)
# lane_light: 0 = the lane has no light, 1 + TrafficLight code otherwise (unknown/green/yellow/red)
NUM_LIGHT_STATES = 1 + len(types.TrafficLight)
HISTORY_STEP_S = controller_lib.LOG_DT_S  # [s] one sim step of Observation histories


@dataclasses.dataclass(frozen=True)
class FeatureConfig:
    """What the scene encoder sees; every radius is measured from the ego rear axle."""

    history_frames: int = 11  # frames of 2 s history incl. now (every history_stride_steps)
    history_stride_steps: int = 2  # sim steps between frames (0.2 s at 0.1 s)
    max_agents: int = 32
    agent_radius_m: float = 60.0
    max_lanes: int = 48  # lane pieces
    lane_piece_m: float = 20.0  # lanes are cut into pieces of about this length [m]
    points_per_lane: int = 10  # resampled points per piece
    lane_radius_m: float = 60.0
    max_static: int = 8
    static_radius_m: float = 40.0


@dataclasses.dataclass(frozen=True)
class SceneFeatures:
    """Ego-frame scene arrays, batch first (numpy or torch; every field the same kind).

    ego_history (B, T, 6) [x, y, cos h, sin h, vx, vy] box centre, ego_history_mask (B, T);
    ego_dynamics (B, 3) [v m/s, a m/s^2, steering rad];
    agents (B, A, T, 6) like ego_history, agents_mask (B, A, T), agent_type (B, A) int64
    (index into AGENT_TYPES), agent_size (B, A, 2) [length, width m], agent_valid (B, A);
    lanes (B, L, P, 4) [x, y, cos, sin] centreline points, lane_valid (B, L), lane_route (B, L),
    lane_speed_limit (B, L) [m/s] (0 where unknown), lane_speed_limit_valid (B, L),
    lane_light (B, L) int64 (0 none, 1 + TrafficLight), lane_connector (B, L);
    static (B, S, 4) [x, y, cos h, sin h], static_size (B, S, 2), static_type (B, S) int64
    (index into STATIC_TYPES), static_valid (B, S). Padded entries are zero and masked.
    """

    ego_history: Any
    ego_history_mask: Any
    ego_dynamics: Any
    agents: Any
    agents_mask: Any
    agent_type: Any
    agent_size: Any
    agent_valid: Any
    lanes: Any
    lane_valid: Any
    lane_route: Any
    lane_speed_limit: Any
    lane_speed_limit_valid: Any
    lane_light: Any
    lane_connector: Any
    static: Any
    static_size: Any
    static_type: Any
    static_valid: Any

    @classmethod
    def field_names(cls) -> tuple[str, ...]:
        return tuple(f.name for f in dataclasses.fields(cls))

    @property
    def batch_size(self) -> int:
        return int(self.ego_history.shape[0])

    def map(self, fn) -> "SceneFeatures":
        return SceneFeatures(**{k: fn(getattr(self, k)) for k in self.field_names()})

    def take(self, idx) -> "SceneFeatures":
        """Rows ``idx`` (int array, slice or bool mask) of every field."""
        return self.map(lambda a: a[idx])

    @staticmethod
    def concat(parts: list["SceneFeatures"]) -> "SceneFeatures":
        """Concatenate along the batch axis (all numpy or all torch)."""
        if not parts:
            raise ValueError("SceneFeatures.concat needs at least one part")
        first = parts[0].ego_history
        if isinstance(first, np.ndarray):
            cat = np.concatenate
        else:
            import torch
            cat = torch.cat
        return SceneFeatures(**{k: cat([getattr(p, k) for p in parts], 0)
                                for k in SceneFeatures.field_names()})

    def to_torch(self, device=None) -> "SceneFeatures":
        """Torch tensors (zero-copy from numpy on CPU); already-torch fields are moved."""
        import torch

        def conv(a):
            t = a if isinstance(a, torch.Tensor) else torch.from_numpy(np.ascontiguousarray(a))
            return t if device is None else t.to(device)
        return self.map(conv)

    def to_numpy_dict(self) -> dict[str, np.ndarray]:
        """{field: numpy array}, e.g. for np.savez (no pickle needed)."""
        def conv(a):
            return a if isinstance(a, np.ndarray) else a.detach().cpu().numpy()
        return {k: conv(getattr(self, k)) for k in self.field_names()}

    @classmethod
    def from_numpy_dict(cls, d: dict[str, np.ndarray], prefix: str = "") -> "SceneFeatures":
        """Inverse of to_numpy_dict (keys may carry a ``prefix``); a missing field is an error."""
        missing = [k for k in cls.field_names() if prefix + k not in d]
        if missing:
            raise ValueError(f"scene features: missing field(s) {missing}")
        return cls(**{k: np.asarray(d[prefix + k]) for k in cls.field_names()})


# --------------------------------------------------------------------------- per-map cache

@dataclasses.dataclass(frozen=True)
class _LanePieces:
    """A map's lanes cut into pieces of ~lane_piece_m, each resampled to P points (map frame)."""

    points: np.ndarray  # (Np, P, 2) [m]
    heading: np.ndarray  # (Np, P) [rad] lane direction at each point
    lane: np.ndarray  # (Np,) lane index in the RoadMap
    centre: np.ndarray  # (Np, 2) mean of the piece's points (KD-tree prefilter)
    reach_m: float  # largest distance from a piece centre to one of its points
    tree: Any  # scipy cKDTree over centre, or None for a map with no lanes


_PIECE_CACHE: "weakref.WeakKeyDictionary[maps_lib.RoadMap, dict]" = weakref.WeakKeyDictionary()


def _cut_lane(centerline: np.ndarray, piece_m: float, points: int) -> np.ndarray:
    """(n, P, 2) pieces of equal arc length (n = round(length / piece_m), at least 1): cut by
    arc length only, so the pieces move with the map under a rigid transform."""
    c = np.asarray(centerline, dtype=np.float64)
    c = c[geometry.distinct_points(c, 1e-9)]
    if len(c) < 2:
        return np.repeat(c[:1][None], points, axis=1) if len(c) else np.zeros((0, points, 2))
    s = geometry.arc_length(c)
    n = max(1, int(round(s[-1] / piece_m)))
    edges = np.linspace(0.0, s[-1], n + 1)
    t = edges[:-1, None] + (edges[1:] - edges[:-1])[:, None] * np.linspace(0.0, 1.0, points)[None]
    return geometry.interpolate_at_arc_length(t, s, c)


def _point_heading(pts: np.ndarray) -> np.ndarray:
    """(..., P) direction [rad] of (..., P, 2) polylines: central differences, one-sided at ends."""
    d = np.gradient(pts, axis=-2)
    return np.arctan2(d[..., 1], d[..., 0])


def lane_pieces(road: maps_lib.RoadMap, cfg: FeatureConfig) -> _LanePieces:
    """The map's lane pieces for cfg, built once per RoadMap (maps are reused across steps)."""
    cache = _PIECE_CACHE.setdefault(road, {})
    key = (cfg.lane_piece_m, cfg.points_per_lane)
    if key not in cache:
        parts, lanes = [], []
        for i, lane in enumerate(road.lanes):
            p = _cut_lane(lane.centerline, cfg.lane_piece_m, cfg.points_per_lane)
            parts.append(p)
            lanes.append(np.full(len(p), i, np.int64))
        pts = np.concatenate(parts) if parts else np.zeros((0, cfg.points_per_lane, 2))
        lane = np.concatenate(lanes) if lanes else np.zeros(0, np.int64)
        centre = pts.mean(1)
        reach = float(np.linalg.norm(pts - centre[:, None], axis=-1).max(initial=0.0))
        tree = scipy.spatial.cKDTree(centre) if len(pts) else None
        cache[key] = _LanePieces(pts, _point_heading(pts), lane, centre, reach, tree)
    return cache[key]


# --------------------------------------------------------------------------- build

def _frame(ego_pose: np.ndarray, ndim: int):
    """cos, sin, x, y, heading of ego poses (B, 3) shaped to broadcast over (B, ...) arrays."""
    shape = (len(ego_pose),) + (1,) * (ndim - 1)
    h = ego_pose[:, 2].reshape(shape)
    return np.cos(h), np.sin(h), ego_pose[:, 0].reshape(shape), ego_pose[:, 1].reshape(shape), h


def _points_to_ego(x: np.ndarray, y: np.ndarray, ego_pose: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    c, s, ex, ey, _ = _frame(ego_pose, x.ndim)
    dx, dy = x - ex, y - ey
    return c * dx + s * dy, -s * dx + c * dy


def _motion(tr: types.Trajectory, ego_pose: np.ndarray) -> np.ndarray:
    """(B, ..., 6) ego-frame [x, y, cos h, sin h, vx, vy] of (B, ...) box tracks."""
    x, y = _points_to_ego(tr.x, tr.y, ego_pose)
    c, s, _, _, eh = _frame(ego_pose, tr.x.ndim)
    dh = tr.heading - eh
    vx, vy = c * tr.vx + s * tr.vy, -s * tr.vx + c * tr.vy
    return np.stack([x, y, np.cos(dh), np.sin(dh), vx, vy], -1)


def _history_index(h: int, cfg: FeatureConfig) -> np.ndarray:
    """(T,) indices into an H-step history (last = now), oldest first; -1 before the history."""
    back = np.arange(cfg.history_frames - 1, -1, -1) * cfg.history_stride_steps
    return (h - 1) - back


def _take_history(tr: types.Trajectory, idx: np.ndarray) -> tuple[types.Trajectory, np.ndarray]:
    """Frames idx of (..., H) tracks and (T,) whether each frame lies inside the history."""
    ok = idx >= 0
    safe = np.where(ok, idx, 0)
    return tr.map(lambda a: a[..., safe]), ok


def _nearest(dist: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
    """Indices (B, k) of the k smallest finite entries of dist (B, N), nearest first, and their
    validity; a stable sort keeps ties in object order (deterministic)."""
    n = dist.shape[1]
    order = np.argsort(dist, axis=1, kind="stable")[:, :k]
    if n < k:
        order = np.pad(order, ((0, 0), (0, k - n)))
    valid = np.isfinite(np.take_along_axis(dist, order, 1)) & (np.arange(k) < n)[None]
    return order, valid


def _objects(obs: planners_lib.Observation, cfg: FeatureConfig, ego_pose: np.ndarray) -> dict:
    """Agents (moving categories) and static objects, nearest first within their radii."""
    tr = obs.agents
    b, n, h = tr.shape
    rows = np.arange(b)[:, None]
    now_valid = tr.valid[:, :, -1]  # (B, N) must be observed now to be seen at all
    x_now, y_now = _points_to_ego(tr.x[:, :, -1], tr.y[:, :, -1], ego_pose)
    dist = np.hypot(x_now, y_now)  # (B, N) [m] box centre to ego rear axle
    cats = np.asarray(obs.categories)
    out = {}

    # agents: histories at the history frames
    is_agent = np.isin(cats, [int(c) for c in AGENT_TYPES]) & now_valid & (dist <= cfg.agent_radius_m)
    order, valid = _nearest(np.where(is_agent, dist, np.inf), cfg.max_agents)  # (B, A)
    idx = _history_index(h, cfg)
    sel = tr.map(lambda a: a[rows, order])  # (B, A, H)
    hist, ok = _take_history(sel, idx)  # (B, A, T)
    mask = hist.valid & ok[None, None] & valid[..., None]
    out["agents"] = np.where(mask[..., None], _motion(hist, ego_pose), 0.0)
    out["agents_mask"] = mask
    type_id = np.searchsorted(np.array([int(c) for c in AGENT_TYPES]), cats[rows, order])
    out["agent_type"] = np.where(valid, type_id, 0).astype(np.int64)
    out["agent_size"] = np.where(valid[..., None], np.stack(
        [sel.length[..., -1], sel.width[..., -1]], -1), 0.0)
    out["agent_valid"] = valid

    # static objects: pose and size now
    is_static = np.isin(cats, list(types.STATIC_CATEGORIES)) & now_valid & (dist <= cfg.static_radius_m)
    order, valid = _nearest(np.where(is_static, dist, np.inf), cfg.max_static)  # (B, S)
    now = tr.map(lambda a: a[rows, order, -1])  # (B, S)
    m = _motion(now, ego_pose)[..., :STATIC_DIM]
    out["static"] = np.where(valid[..., None], m, 0.0)
    out["static_size"] = np.where(valid[..., None], np.stack([now.length, now.width], -1), 0.0)
    type_id = np.searchsorted(np.array([int(c) for c in STATIC_TYPES]), cats[rows, order])
    out["static_type"] = np.where(valid, type_id, 0).astype(np.int64)
    out["static_valid"] = valid
    return out


def _route_lanes(obs: planners_lib.Observation, b: int) -> np.ndarray:
    """Lane indices of scene b's route: its route_lane_ids plus the lanes its reference path
    runs on (the runner derives the path from the driven lanes when no route is given)."""
    road = obs.maps[b]
    ids = [road.lane_index[l] for l in obs.route_lane_ids[b] if l in road.lane_index]
    return np.unique(np.r_[np.asarray(ids, np.int64), np.asarray(obs.routes[b].lane_index, np.int64)])


def _lanes(obs: planners_lib.Observation, cfg: FeatureConfig, ego_pose: np.ndarray) -> dict:
    """The max_lanes lane pieces nearest the ego rear axle (by nearest point), within radius."""
    b = len(ego_pose)
    lcount, p = cfg.max_lanes, cfg.points_per_lane
    pts = np.zeros((b, lcount, p, 2))
    heading = np.zeros((b, lcount, p))
    lane = np.full((b, lcount), -1, np.int64)
    route = np.zeros((b, lcount), bool)
    limit = np.full((b, lcount), np.nan)
    connector = np.zeros((b, lcount), bool)
    for i in range(b):  # one map per scene: a short loop over B, all piece work vectorised
        road = obs.maps[i]
        pieces = lane_pieces(road, cfg)
        if pieces.tree is None:
            continue
        cand = np.asarray(pieces.tree.query_ball_point(ego_pose[i, :2], cfg.lane_radius_m + pieces.reach_m),
                          np.int64)
        if len(cand) == 0:
            continue
        cand.sort()  # the tree's order is not part of the scene: make the tie order canonical
        d = np.linalg.norm(pieces.points[cand] - ego_pose[i, :2], axis=-1).min(1)  # (Nc,) [m]
        keep = d <= cfg.lane_radius_m
        cand, d = cand[keep], d[keep]
        top = cand[np.argsort(d, kind="stable")[:lcount]]
        k = len(top)
        pts[i, :k] = pieces.points[top]
        heading[i, :k] = pieces.heading[top]
        lane[i, :k] = pieces.lane[top]
        route[i, :k] = np.isin(pieces.lane[top], _route_lanes(obs, i))
        limit[i, :k] = metric_maps.metric_speed_limit(road)[pieces.lane[top]]
        connector[i, :k] = road.is_connector[pieces.lane[top]]
    valid = lane >= 0
    x, y = _points_to_ego(pts[..., 0], pts[..., 1], ego_pose)
    dh = heading - ego_pose[:, 2][:, None, None]
    feats = np.where(valid[..., None, None], np.stack([x, y, np.cos(dh), np.sin(dh)], -1), 0.0)
    # traffic light of each piece's lane, batched: (B, L, K) lane match against light_lanes
    light_lanes = np.asarray(obs.light_lanes, np.int64)
    codes = np.asarray(obs.traffic_lights, np.int64)
    match = (lane[:, :, None] == light_lanes[:, None, :]) & (light_lanes[:, None, :] >= 0) & valid[..., None]
    first = match.argmax(-1)
    light = np.where(match.any(-1), 1 + np.take_along_axis(codes, first, 1), 0)
    known = np.isfinite(limit) & valid
    return {"lanes": feats, "lane_valid": valid, "lane_route": route & valid,
            "lane_speed_limit": np.where(known, limit, 0.0), "lane_speed_limit_valid": known,
            "lane_light": light.astype(np.int64), "lane_connector": connector & valid}


def build_features(obs: planners_lib.Observation, cfg: FeatureConfig) -> SceneFeatures:
    """Ego-frame SceneFeatures (numpy; float32 / bool / int64) for the whole observation batch."""
    ego_pose = np.asarray(obs.ego_state, np.float64)[:, [StateIndex.X, StateIndex.Y, StateIndex.HEADING]]
    ego = obs.ego_history.map(lambda a: a[:, 0])  # (B, H)
    hist, ok = _take_history(ego, _history_index(ego.shape[-1], cfg))  # (B, T)
    ego_mask = hist.valid & ok[None]
    st = np.asarray(obs.ego_state, np.float64)
    out = {
        "ego_history": np.where(ego_mask[..., None], _motion(hist, ego_pose), 0.0),
        "ego_history_mask": ego_mask,
        "ego_dynamics": st[:, [StateIndex.VELOCITY, StateIndex.ACCELERATION, StateIndex.STEERING_ANGLE]],
    }
    out.update(_objects(obs, cfg, ego_pose))
    out.update(_lanes(obs, cfg, ego_pose))

    def cast(a: np.ndarray) -> np.ndarray:
        if a.dtype == np.float64:
            return a.astype(np.float32)
        return np.ascontiguousarray(a)
    return SceneFeatures(**{k: cast(v) for k, v in out.items()})

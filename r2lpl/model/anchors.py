"""The anchor library: the planner's action space (METHOD.md §1).

K trajectory anchors, each 20 rear-axle poses (x [m], y [m], heading [rad]) in the ego frame
(rear axle at the origin, heading along +x) at 0.2 s … 4.0 s. Built by k-means over expert
futures; anchor ``stop_index`` is exactly "stand still" (all zeros) and is always kept.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
from typing import Literal

import numpy as np

from r2lpl.model import io as io_lib
from r2lpl.sim import types

ANCHOR_DT_S = 0.2  # [s] between anchor poses
ANCHOR_STEPS = 20  # poses per anchor (4.0 s)
ANCHOR_TIMES_S = (np.arange(1, ANCHOR_STEPS + 1) * ANCHOR_DT_S)  # (20,) [s] 0.2 … 4.0
ANCHOR_TIMES_S.setflags(write=False)  # shared module constant: nobody may edit it in place
Preset = Literal["tiny", "cpu", "paper"]  # the model sizes (model.planner.PRESETS): tiny = tests
PRESET_K: dict[str, int] = {"tiny": 64, "cpu": 1024, "paper": 4096}
# Vehicles whose logs are also expert futures: their motion is car-like, pedestrians' is not.
AGENT_FUTURE_CATEGORIES = (int(types.ObjectCategory.VEHICLE),)
_DIST_BLOCK = 1 << 23  # distance entries per block in k-means (64 MB of float64)
_LIBRARY_KEYS = ("poses", "stop_index", "params_json", "id")


def library_id(poses: np.ndarray, params: dict) -> str:
    """16 hex of sha256 over the float32 pose bytes and the canonical JSON of params."""
    h = hashlib.sha256(np.ascontiguousarray(poses, dtype=np.float32).tobytes())
    h.update(json.dumps(params, sort_keys=True, separators=(",", ":")).encode())
    return h.hexdigest()[:16]


@dataclasses.dataclass(frozen=True)
class AnchorLibrary:
    """poses (K, 20, 3) float32 ego-frame rear-axle (x [m], y [m], heading [rad]) at
    ANCHOR_TIMES_S; ``stop_index`` is the all-zero anchor; ``params`` how it was built
    (k, seed, iterations, source, num_futures); ``id`` identifies poses + params."""

    poses: np.ndarray
    stop_index: int
    params: dict
    id: str

    @property
    def times_s(self) -> np.ndarray:
        return ANCHOR_TIMES_S.copy()

    @property
    def size(self) -> int:
        return int(self.poses.shape[0])

    @classmethod
    def create(cls, poses: np.ndarray, stop_index: int, params: dict) -> "AnchorLibrary":
        poses = np.ascontiguousarray(poses, dtype=np.float32)
        assert poses.ndim == 3 and poses.shape[1:] == (ANCHOR_STEPS, 3), poses.shape
        assert not poses[stop_index].any(), "the stop anchor must be all zeros"
        return cls(poses, int(stop_index), dict(params), library_id(poses, params))


# --------------------------------------------------------------------------- frames

def _broadcast_pose(ego_pose: np.ndarray, ndim: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """x, y, heading of ego poses (B, 3) (or (3,)) shaped to broadcast against (B, ..., ) arrays."""
    ego = np.asarray(ego_pose, dtype=np.float64)
    lead = ego.shape[:-1]
    shape = lead + (1,) * (ndim - len(lead))
    return ego[..., 0].reshape(shape), ego[..., 1].reshape(shape), ego[..., 2].reshape(shape)


def to_map_frame(anchor_poses: np.ndarray, ego_pose: np.ndarray) -> np.ndarray:
    """Ego-frame poses (B, ..., 3) (e.g. (B, C, 20, 3)) → map frame of rear-axle ego_pose (B, 3)."""
    p = np.asarray(anchor_poses, dtype=np.float64)
    ex, ey, eh = _broadcast_pose(ego_pose, p.ndim - 1)
    c, s = np.cos(eh), np.sin(eh)
    x = ex + c * p[..., 0] - s * p[..., 1]
    y = ey + s * p[..., 0] + c * p[..., 1]
    return np.stack([x, y, types.wrap_angle(p[..., 2] + eh)], -1)


def to_ego_frame(poses: np.ndarray, ego_pose: np.ndarray) -> np.ndarray:
    """Map-frame poses (B, ..., 3) → ego frame of rear-axle ego_pose (B, 3); inverse of to_map_frame."""
    p = np.asarray(poses, dtype=np.float64)
    ex, ey, eh = _broadcast_pose(ego_pose, p.ndim - 1)
    c, s = np.cos(eh), np.sin(eh)
    dx, dy = p[..., 0] - ex, p[..., 1] - ey
    return np.stack([c * dx + s * dy, -s * dx + c * dy, types.wrap_angle(p[..., 2] - eh)], -1)


# --------------------------------------------------------------------------- expert futures

def _rear_axle(tracks: types.Trajectory, lengths: np.ndarray, is_ego: np.ndarray) -> np.ndarray:
    """(N, T, 3) rear-axle poses from box-centre tracks (N, T). Other vehicles' rear axles are
    unknown: we place them like the ego's, scaled by box length (same proportions)."""
    offset = np.where(is_ego[:, None], types.EGO.rear_axle_to_center_m,
                      types.EGO.rear_axle_to_center_m / types.EGO.length_m * lengths)
    h = tracks.heading
    return np.stack([tracks.x - offset * np.cos(h), tracks.y - offset * np.sin(h), h], -1)


def scenario_futures(scenario: types.Scenario, stride_steps: int = 5,
                     include_agents: bool = True) -> np.ndarray:
    """(M, 20, 3) ego-frame rear-axle futures of one scenario (every fully valid 4 s window)."""
    ratio = ANCHOR_DT_S / scenario.dt
    step = int(round(ratio))
    if step < 1 or abs(ratio - step) > 1e-6:
        raise ValueError(f"scenario {scenario.scenario_id!r}: dt {scenario.dt} s does not divide "
                         f"the anchor step {ANCHOR_DT_S} s")
    cats = np.asarray(scenario.categories)
    rows = np.zeros(len(cats), bool)
    rows[0] = True  # the ego log
    if include_agents:
        rows |= np.isin(cats, AGENT_FUTURE_CATEGORIES)
    tr = scenario.tracks.map(lambda a: a[rows])
    t_all = tr.shape[-1]
    span = ANCHOR_STEPS * step
    starts = np.arange(0, t_all - span, stride_steps)
    if len(starts) == 0:
        return np.zeros((0, ANCHOR_STEPS, 3), np.float32)
    lengths = np.where(tr.valid, tr.length, 0.0).max(axis=1)  # (N,) one box size per track
    rear = _rear_axle(tr, lengths[:, None], (np.arange(len(rows))[rows] == 0))  # (N, T, 3)
    idx = starts[:, None] + np.arange(0, span + 1, step)[None]  # (W, 21): now + 20 future steps
    # (N, W) every log step of the window observed, not only the sampled ones: a gap means a
    # lost track, and the poses around it may belong to a re-associated object
    full = starts[:, None] + np.arange(span + 1)[None]
    valid = tr.valid[:, full].all(axis=-1)
    win = rear[:, idx]  # (N, W, 21, 3)
    fut = to_ego_frame(win[:, :, 1:], win[:, :, 0])  # (N, W, 20, 3)
    return fut[valid].astype(np.float32)


def expert_futures(scenario_set: types.ScenarioSet, stride_steps: int = 5,
                   include_agents: bool = True) -> np.ndarray:
    """(M, 20, 3) ego-frame rear-axle 4 s futures at 0.2 s from the ego logs (and other
    vehicles' logs) of a scenario set, one window every ``stride_steps`` log steps; only
    windows whose every log step (now … now + 4 s) is valid."""
    parts = [scenario_futures(s, stride_steps, include_agents) for s in scenario_set.scenarios]
    if not parts:
        return np.zeros((0, ANCHOR_STEPS, 3), np.float32)
    return np.concatenate(parts, 0)


# --------------------------------------------------------------------------- k-means

def _sq_dists(x: np.ndarray, c: np.ndarray) -> np.ndarray:
    """(M, K) squared distances (for few centres: the k-means++ start)."""
    return np.maximum((x * x).sum(1)[:, None] - 2.0 * x @ c.T + (c * c).sum(1)[None], 0.0)


def _assign(x: np.ndarray, c: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Nearest centre (M,) and its squared distance (M,), in row blocks so that the (M, K)
    matrix never exists whole (200k futures x 4096 anchors would be 6.5 GB)."""
    cn = (c * c).sum(1)
    rows = max(1, _DIST_BLOCK // len(c))
    idx = np.empty(len(x), np.int64)
    d2 = np.empty(len(x))
    for i in range(0, len(x), rows):
        xb = x[i:i + rows]
        d = (xb * xb).sum(1)[:, None] - 2.0 * xb @ c.T + cn[None]
        idx[i:i + rows] = d.argmin(1)
        d2[i:i + rows] = np.maximum(np.take_along_axis(d, idx[i:i + rows, None], 1)[:, 0], 0.0)
    return idx, d2


def _kmeans_pp(x: np.ndarray, fixed: np.ndarray, k: int, rng: np.random.Generator) -> np.ndarray:
    """k-means++ seeding (Arthur & Vassilvitskii 2007) of k centres after the fixed ones."""
    centres = [c for c in fixed]
    d2 = _sq_dists(x, fixed).min(1)
    for _ in range(k):
        total = d2.sum()
        if total <= 0.0:  # every point already coincides with a centre
            raise ValueError("fewer distinct expert futures than anchors requested")
        i = int(rng.choice(len(x), p=d2 / total))
        centres.append(x[i])
        d2 = np.minimum(d2, ((x - x[i]) ** 2).sum(1))
    return np.stack(centres)


MAX_KMEANS_FUTURES = 50_000  # futures k-means runs over; more are subsampled (seeded)


def build_anchor_library(futures: np.ndarray, k: int, seed: int = 0, iterations: int = 50,
                         source: str = "expert_futures", max_futures: int = MAX_KMEANS_FUTURES
                         ) -> AnchorLibrary:
    """K anchors by k-means (k-means++ seeding, Lloyd iterations) over flattened futures
    (M, 20, 3); anchor 0 is the fixed all-zero stop anchor (METHOD.md §1), so standing-still
    futures join it instead of making a near-duplicate. Deterministic given ``seed``.

    Headings are unwrapped along each future first, so a turn through ±pi averages smoothly.
    Beyond ``max_futures`` a seeded uniform subset is clustered: an 840-scenario pool holds
    ~500k futures (other vehicles' included), and k-means++ seeding over all of them took
    longer than the whole pretraining budget for a negligible change in the anchors.
    """
    futures = np.asarray(futures, dtype=np.float64)
    if futures.ndim != 3 or futures.shape[1:] != (ANCHOR_STEPS, 3):
        raise ValueError(f"futures must be (M, {ANCHOR_STEPS}, 3), got {futures.shape}")
    if k < 2:
        raise ValueError(f"k={k}: an anchor library needs the stop anchor and at least one more")
    rng = np.random.default_rng(seed)
    if len(futures) > max_futures:
        futures = futures[np.sort(rng.choice(len(futures), max_futures, replace=False))]
    f = futures.copy()
    f[..., 2] = np.unwrap(np.concatenate([np.zeros((len(f), 1)), f[..., 2]], 1), axis=1)[:, 1:]
    x = f.reshape(len(f), -1)
    distinct = len(np.unique(x[np.abs(x).sum(1) > 0].round(6), axis=0))
    if distinct < k - 1:
        raise ValueError(f"{len(x)} expert futures hold {distinct} distinct moving ones, fewer than "
                         f"the {k - 1} anchors to place: add scenarios or lower stride_steps / k")
    stop = np.zeros((1, x.shape[1]))
    centres = _kmeans_pp(x, stop, k - 1, rng)  # (k, D), row 0 = stop
    for _ in range(iterations):
        assign, d2 = _assign(x, centres)
        counts = np.bincount(assign, minlength=k)
        sums = np.zeros_like(centres)
        np.add.at(sums, assign, x)
        new = np.where(counts[:, None] > 0, sums / np.maximum(counts, 1)[:, None], centres)
        # an empty cluster takes the point farthest from its centre: no anchor goes to waste
        empty = np.flatnonzero(counts == 0)
        if len(empty):
            far = np.argsort(-d2, kind="stable")[:len(empty)]
            new[empty] = x[far]
        new[0] = 0.0  # the stop anchor never moves
        if np.array_equal(new, centres):
            break
        centres = new
    poses = centres.reshape(k, ANCHOR_STEPS, 3)
    poses[..., 2] = types.wrap_angle(poses[..., 2])
    params = {"k": int(k), "seed": int(seed), "iterations": int(iterations), "source": str(source),
              "num_futures": int(len(futures)), "max_futures": int(max_futures)}
    return AnchorLibrary.create(poses, 0, params)


# --------------------------------------------------------------------------- storage

def save_library(lib: AnchorLibrary, path: str | os.PathLike) -> None:
    """Write ``lib`` as .npz (no pickle), atomically and byte-deterministically."""
    io_lib.save_npz(path, {"poses": lib.poses, "stop_index": np.int64(lib.stop_index),
                           "params_json": np.str_(json.dumps(lib.params, sort_keys=True)), "id": np.str_(lib.id)})


def load_library(path: str | os.PathLike) -> AnchorLibrary:
    """Read a library written by save_library; the id is recomputed and must match."""
    try:
        with np.load(path, allow_pickle=False) as z:
            fields = {k: z[k] for k in z.files if k in _LIBRARY_KEYS}
    except Exception as e:  # zip/format errors: one line naming the file
        raise ValueError(f"anchor library {path}: not a readable .npz ({type(e).__name__}: {e})") from None
    missing = [k for k in _LIBRARY_KEYS if k not in fields]
    if missing:
        raise ValueError(f"anchor library {path}: missing field(s) {missing}; rebuild it")
    poses = fields["poses"].astype(np.float32)
    stop_index = int(fields["stop_index"])
    params = json.loads(str(fields["params_json"]))
    stored_id = str(fields["id"])
    if poses.ndim != 3 or poses.shape[1:] != (ANCHOR_STEPS, 3):
        raise ValueError(f"anchor library {path}: poses has shape {poses.shape}, expected (K, 20, 3)")
    if not 0 <= stop_index < len(poses) or poses[stop_index].any():
        raise ValueError(f"anchor library {path}: stop_index {stop_index} is not an all-zero anchor")
    if library_id(poses, params) != stored_id:
        raise ValueError(f"anchor library {path}: stored id {stored_id} does not match its contents "
                         "(file edited or corrupt); rebuild it")
    return AnchorLibrary(poses, stop_index, params, stored_id)

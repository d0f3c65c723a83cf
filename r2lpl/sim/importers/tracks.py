"""Tracks on the 10 Hz grid and the scenario they make, for the real-data importers
(FORMAT.md): resampling, finite-difference velocities, the Savitzky-Golay fit of a noisy ego
track, and `finish_scenario` (the span the ego is known and consistent in, its route).
Units: metres, seconds, radians.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import scipy.signal

from r2lpl.sim import types
from r2lpl.sim.importers import common
from r2lpl.sim.importers import lanes as lanes_lib

CURRENT_STEP = 20  # 2 s of history where the log is long enough
LICENCE = "CC BY-NC-SA 4.0"
JUMP_SPEED_MPS = 3.0  # [m/s] one-step speed this far off its neighbours is a position glitch
TAIL_GLITCH_STEPS = 10  # a glitch in the last second ends the scenario there
EDGE_MISMATCH_MPS = 1.0  # [m/s] position-difference vs logged speed, tolerated at the log ends
SMOOTHING_POLYORDER = 3  # the ego-pose Savitzky-Golay fit is cubic (keeps a steady jerk)


# ------------------------------------------------------------------ time series
def interpolate_to_grid(t_src: np.ndarray, values: np.ndarray, t_grid: np.ndarray,
                        max_gap_s: float = 0.25, tol_s: float = 0.05) -> tuple[np.ndarray, np.ndarray]:
    """Linear interpolation of samples (K,) x (K, D) onto grid times (T,).

    A grid time is valid when it lies between two samples at most ``max_gap_s`` apart or
    within ``tol_s`` of a sample. Angles must be unwrapped by the caller.
    """
    order = np.argsort(t_src, kind="stable")
    t, v = np.asarray(t_src, dtype=np.float64)[order], np.asarray(values, dtype=np.float64)[order]
    out = np.stack([np.interp(t_grid, t, v[:, d]) for d in range(v.shape[1])], axis=-1)
    i = np.clip(np.searchsorted(t, t_grid), 1, max(len(t) - 1, 1))
    if len(t) > 1:
        inside = (t_grid >= t[0]) & (t_grid <= t[-1]) & (t[i] - t[i - 1] <= max_gap_s)
    else:
        inside = np.zeros(len(t_grid), dtype=bool)
    j = np.clip(np.searchsorted(t, t_grid), 0, len(t) - 1)
    near = np.minimum(np.abs(t[j] - t_grid), np.abs(t[np.maximum(j - 1, 0)] - t_grid)) <= tol_s
    return out, inside | near


def velocity_from_positions(x: np.ndarray, y: np.ndarray, valid: np.ndarray,
                            dt: float = common.DT_S, window: int = 9) -> tuple[np.ndarray, np.ndarray]:
    """Smoothed finite-difference velocity [m/s] of (T,) positions, per contiguous valid run
    (Savitzky-Golay derivative, quadratic, ``window`` steps; shorter runs use np.gradient)."""
    vx, vy = np.zeros_like(x), np.zeros_like(y)
    for start, stop in valid_runs(valid):
        n = stop - start
        if n < 2:
            continue
        w = min(window, n if n % 2 else n - 1)
        for src, dst in ((x, vx), (y, vy)):
            seg = src[start:stop]
            dst[start:stop] = (scipy.signal.savgol_filter(seg, w, 2, deriv=1, delta=dt)
                               if w >= 5 else np.gradient(seg, dt))
    return vx, vy


def smooth_poses(x: np.ndarray, y: np.ndarray, heading: np.ndarray, valid: np.ndarray, window_s: float,
                 dt: float = common.DT_S, polyorder: int = SMOOTHING_POLYORDER) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Savitzky-Golay fit of a (T,) drive's x, y [m] and heading [rad] over a window_s [s] window,
    per contiguous valid run (heading unwrapped first; not wrapped back).

    For sources whose poses are annotated boxes with centimetres of jitter (nuScenes), whose
    second differences then reach tens of m/s^2. ``window_s <= 0`` returns the inputs
    themselves (the raw poses, untouched); a run shorter than the window is fitted over the
    longest odd window it holds, and one of at most ``polyorder + 1`` steps is left raw.
    """
    if window_s <= 0.0:
        return x, y, heading
    x, y, heading = (np.array(a, dtype=np.float64) for a in (x, y, heading))
    steps = int(round(window_s / dt)) + 1
    steps += 1 - steps % 2  # an odd number of samples: window_s = 3 s -> 31 steps
    for start, stop in valid_runs(valid):
        w = min(steps, (stop - start) if (stop - start) % 2 else (stop - start) - 1)
        if w <= polyorder + 1:
            continue
        for arr, unwrap in ((x, False), (y, False), (heading, True)):
            seg = np.unwrap(arr[start:stop]) if unwrap else arr[start:stop]
            arr[start:stop] = scipy.signal.savgol_filter(seg, w, polyorder)
    return x, y, heading


def valid_runs(valid: np.ndarray) -> list[tuple[int, int]]:
    """[start, stop) index pairs of the contiguous True runs of a (T,) mask."""
    edges = np.diff(np.concatenate([[0], valid.astype(np.int8), [0]]))
    return list(zip(np.flatnonzero(edges == 1), np.flatnonzero(edges == -1)))


def stack_tracks(rows: list[dict[str, np.ndarray]]) -> types.Trajectory:
    """(N, T) Trajectory from per-track dicts of (T,) arrays (missing velocity fields: zeros)."""
    num_steps = len(rows[0]["x"])
    out = types.Trajectory.zeros((len(rows), num_steps))
    for i, row in enumerate(rows):
        for f in dataclasses.fields(types.Trajectory):
            if f.name in row:
                getattr(out, f.name)[i] = row[f.name]
    return out


def shift_forward(x: np.ndarray, y: np.ndarray, heading: np.ndarray, offset_m: float):
    """Move points ``offset_m`` along their heading (rear axle -> box centre)."""
    return x + offset_m * np.cos(heading), y + offset_m * np.sin(heading)


# ------------------------------------------------------------------ scenario assembly
def finish_scenario(path, *, scenario_id: str, map_data: types.MapData, source: str,
                    track_ids: list[str], categories: list[int], tracks: types.Trajectory,
                    metadata: dict, traffic_lights: dict[str, np.ndarray] | None = None,
                    velocities_from_positions: bool = False, ego_smoothing_s: float = 0.0) -> types.Scenario:
    """Trim to the longest span where the ego (row 0) is valid, without log ends where its
    positions contradict its logged velocities and before any ego position jump in the
    last second; drop empty tracks, smooth the ego's poses over ``ego_smoothing_s`` [s] if
    positive (`smooth_poses`, after the jump checks, which need the raw steps), derive
    velocities if asked (else keep the source's), pick ``current_step`` and the route, and
    build the Scenario."""
    assert categories[0] == types.ObjectCategory.EGO
    if len(set(track_ids)) != len(track_ids):
        dup = sorted({t for t in track_ids if track_ids.count(t) > 1})[0]
        raise common.SourceError(path, "two source tracks map to this id", f"track {dup}", "track_id")
    notes = metadata.setdefault("notes", [])
    runs = valid_runs(tracks.valid[0])
    if not runs:
        raise common.SourceError(path, "the ego is never observed", f"track {track_ids[0]}", "valid")
    start, stop = max(runs, key=lambda r: r[1] - r[0])
    if not velocities_from_positions:
        a, b = consistent_span(*(getattr(tracks, f)[0, start:stop] for f in ("x", "y", "vx", "vy")))
        if (a, b) != (0, stop - start):
            notes.append(f"the logged ego's positions disagree with its velocities by > "
                         f"{EDGE_MISMATCH_MPS} m/s in the first/last second (a source smoothing "
                         f"artefact): source steps [{start}, {start + a}) and [{start + b}, {stop}) dropped")
            start, stop = start + a, start + b
    jumps = start + ego_position_jumps(tracks.xy[0, start:stop], tracks.heading[0, start:stop])
    tail = jumps[jumps >= stop - TAIL_GLITCH_STEPS]
    if len(tail):
        notes.append(f"the logged ego jumps at source step {int(tail[0])} near the end "
                     f"(a source artefact): trimmed there")
        stop = int(tail[0])
    if len(jumps) > len(tail):
        notes.append(f"the logged ego jumps at source steps {jumps[jumps < stop].tolist()} "
                     "(a source artefact, kept as logged)")
    if stop - start < 2:
        raise common.SourceError(path, "the ego is observed at fewer than 2 consecutive steps",
                          f"track {track_ids[0]}", "valid")
    if (start, stop) != (0, tracks.shape[1]):
        notes.append(f"kept source steps [{start}, {stop}) where the ego is known")
    tracks = tracks.map(lambda a: a[:, start:stop])
    keep = np.flatnonzero(tracks.valid.any(axis=1) | (np.arange(len(track_ids)) == 0))
    tracks = tracks.map(lambda a: a[keep])
    if ego_smoothing_s > 0.0:
        ex, ey, eh = smooth_poses(tracks.x[0], tracks.y[0], tracks.heading[0], tracks.valid[0], ego_smoothing_s)
        tracks = dataclasses.replace(tracks, x=tracks.x.copy(), y=tracks.y.copy(), heading=tracks.heading.copy())
        tracks.x[0], tracks.y[0], tracks.heading[0] = ex, ey, eh
    if velocities_from_positions:
        vel = [velocity_from_positions(x, y, v) for x, y, v in zip(tracks.x, tracks.y, tracks.valid)]
        tracks = dataclasses.replace(tracks, vx=np.array([v[0] for v in vel]),
                                     vy=np.array([v[1] for v in vel]))
    for name in ("x", "y", "heading", "vx", "vy", "length", "width"):
        if not np.isfinite(getattr(tracks, name)[tracks.valid]).all():
            raise common.SourceError(path, "NaN or infinite value in a valid step", None, name)
    tracks = dataclasses.replace(tracks, heading=types.wrap_angle(tracks.heading))
    tracks = tracks.map(lambda a: a if a.dtype == bool else np.where(tracks.valid, a, 0.0))
    num_steps = stop - start
    route = lanes_lib.route_from_ego(map_data.lanes, tracks.xy[0], tracks.heading[0])
    if not route:
        raise common.SourceError(path, f"the logged ego never comes within {lanes_lib.ROUTE_SEARCH_RADIUS_M} m of a "
                          "lane in its driving direction, so no route can be derived",
                          f"track {track_ids[0]}", "position")
    lights = {k: v[start:stop] for k, v in (traffic_lights or {}).items()}
    if not notes:
        del metadata["notes"]
    metadata = {"licence": LICENCE, **metadata, "source_step_offset": int(start)}
    return types.Scenario(
        scenario_id=scenario_id, scenario_type=types.UNKNOWN_SCENARIO_TYPE,
        map_id=map_data.map_id, dt=common.DT_S, num_steps=int(num_steps),
        current_step=int(min(CURRENT_STEP, num_steps // 2)), route_lane_ids=route,
        track_ids=[track_ids[i] for i in keep],
        categories=np.asarray([categories[i] for i in keep], dtype=np.int8),
        tracks=tracks, traffic_lights=lights, source=source, metadata=metadata)


def consistent_span(x: np.ndarray, y: np.ndarray, vx: np.ndarray, vy: np.ndarray,
                    edge_steps: int = 10) -> tuple[int, int]:
    """[start, stop) of a (T,) drive without its edge steps where the one-step position
    speed and the mean of the two logged speeds differ by more than EDGE_MISMATCH_MPS
    (only the first/last ``edge_steps`` steps are examined)."""
    speed = np.hypot(vx, vy)
    bad = np.abs(np.hypot(np.diff(x), np.diff(y)) / common.DT_S - 0.5 * (speed[1:] + speed[:-1])) > EDGE_MISMATCH_MPS
    head = np.flatnonzero(bad[:edge_steps])
    tail = np.flatnonzero(bad[-edge_steps:]) + max(len(bad) - edge_steps, 0)
    start = int(head[-1]) + 1 if len(head) else 0
    stop = int(tail[0]) + 1 if len(tail) else len(x)
    return (start, stop) if stop - start >= 2 else (0, len(x))


def ego_position_jumps(xy: np.ndarray, heading: np.ndarray) -> np.ndarray:
    """Steps k where the (T, 2) drive's signed one-step speed from k-1 to k (along the
    heading) differs from its 5-step median by more than JUMP_SPEED_MPS: a position
    glitch (e.g. a jump backwards), not driving; it would fail every comfort metric."""
    step = np.diff(xy, axis=0)
    speed = (step[:, 0] * np.cos(heading[1:]) + step[:, 1] * np.sin(heading[1:])) / common.DT_S  # (T-1,) [m/s]
    if len(speed) < 5:
        return np.zeros(0, dtype=np.int64)
    median = scipy.signal.medfilt(speed, 5)
    return np.flatnonzero(np.abs(speed - median) > JUMP_SPEED_MPS) + 1

"""How the synthetic traffic's drivers and pedestrians decide, as array code over a batch.

- `idm_accel`: IDM with each driver's parameters;
- `lateral`: the sideways offset of a lane change in progress (a quintic over its duration);
- `right_of_way`: who waits at a conflict (`conflicts`): a driver who yields stops at its stop
  point while a priority vehicle will reach the conflict within its gap acceptance;
- `lane_changes`: MOBIL (incentive and the new follower's safety) and scripted changes, a
  cut-in firing at a bumper gap ahead of the ego;
- `walk`: pedestrians walk their waypoints, waiting at the gate for the signal, a gap in
  traffic and, if asked, the ego to come close.
`bt` is a `batch.Batch`, `st` the vehicles' state dict of `traffic.simulate`.
"""

from __future__ import annotations

import numpy as np

from r2lpl.sim import paths as paths_lib
from r2lpl.sim import types

DT_S = 0.1
PED_GAP_S = 3.5  # [s] pedestrians start crossing when no vehicle arrives sooner
MOBIL_EVERY_STEPS = 5
MOBIL_THRESHOLD_MPS2 = 0.3
MIN_LANE_CHANGE_SPEED_MPS = 2.0
LANE_HALF_WIDTH_M = 1.7  # [m] a vehicle this close to a path counts as in its lane
YIELD_SPEED_FLOOR_MPS = 0.5  # [m/s] arrival time of a priority vehicle uses at least this speed


def quintic(u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Smooth step 0 -> 1 on u in [0, 1] with zero slope and curvature at both ends; and its slope."""
    u = np.clip(u, 0.0, 1.0)
    return u ** 3 * (10 - 15 * u + 6 * u * u), 30 * u * u * (1 - u) ** 2


def idm_accel(v, gap, v_lead, v0, headway, s0, a, b) -> np.ndarray:
    """IDM acceleration with per-driver parameters (idm.py's formula, gap floored at 0.1 m)."""
    s_star = s0 + np.maximum(0.0, v * headway + v * (v - v_lead) / (2.0 * np.sqrt(a * b)))
    ratio = v / np.maximum(v0, 0.1)
    return a * (1.0 - ratio ** 4 - (s_star / np.maximum(gap, 0.1)) ** 2)


def lateral(bt, st: dict, step: int) -> tuple[np.ndarray, np.ndarray]:
    """Lateral offset d [m] and its rate [m/s] of every vehicle (lane change + resting offset)."""
    changing = st["lc_t0"] >= 0
    u = np.where(changing, (step - st["lc_t0"]) / np.maximum(bt.lc_steps, 1.0), 1.0)
    q, dq = quintic(u)
    d = bt.lateral + np.where(changing, st["d0"] * (1.0 - q), 0.0)
    rate = np.where(changing & (u < 1.0), -st["d0"] * dq / (np.maximum(bt.lc_steps, 1.0) * DT_S), 0.0)
    return d, rate


def right_of_way(bt, st: dict, active: np.ndarray, light_gap: np.ndarray, second: bool
                  ) -> tuple[np.ndarray, np.ndarray]:
    """Gap [m] to the stop point of every vehicle that must yield now (inf none), and to whom."""
    c = bt.conf
    gap = np.full((bt.nb, bt.f), np.inf)
    to = np.full((bt.nb, bt.f), -1, np.int64)
    if len(c["b"]) == 0:
        return gap, to
    b, fi, gi = c["b"], c["f"], c["g"]
    on = (st["row"][b, fi] == c["row_f"]) & (st["row"][b, gi] == c["row_g"]) & active[b, fi] & active[b, gi]
    on &= np.where(gi == 0, bt.yields_to_ego[b, fi], True)  # the ego: only for drivers that yield to it
    front_f = 0.5 * bt.length[b, fi]
    on &= st["s"][b, fi] + front_f < c["stop_f"] + 0.5  # not yet committed
    s_g, half_g = st["s"][b, gi], 0.5 * bt.length[b, gi]
    clear = s_g - half_g > c["s_g"] + 1.0
    d_g = c["s_g"] - (s_g + half_g)
    arrive = np.where(d_g > 0, d_g / np.maximum(st["v"][b, gi], YIELD_SPEED_FLOOR_MPS), 0.0)
    stops_before = light_gap[b, gi] < d_g  # it has a red light first
    must = on & ~clear & ~stops_before & (arrive < bt.gap_s[b, fi])
    if not must.any():
        return gap, to
    k = np.flatnonzero(must)
    flat = b[k] * bt.f + fi[k]
    g_k = c["stop_f"][k] - (st["s"][b[k], fi[k]] + front_f[k])
    np.minimum.at(gap.reshape(-1), flat, g_k)
    to.reshape(-1)[flat] = gi[k]
    return gap, to


def lane_changes(bt, st: dict, pose: dict, gap: np.ndarray, lead_v: np.ndarray, acc: np.ndarray,
                  v0: np.ndarray, objects: types.Trajectory, active: np.ndarray, step: int) -> None:
    """MOBIL and scripted lane changes: pick a target path, check safety, start the change."""
    free = active & (st["lc_t0"] < 0) & (st["v"] > MIN_LANE_CHANGE_SPEED_MPS)
    free[:, 0] = False
    scripted = free & (bt.lc_target >= 0) & ~st["lc_done"] & (step >= bt.lc_earliest)
    if bt.lc_gap.any():  # cut-ins fire at a bumper gap ahead of the ego slot
        ex, ey, eh = pose["x"][:, :1], pose["y"][:, :1], pose["heading"][:, :1]
        along = (pose["x"] - ex) * np.cos(eh) + (pose["y"] - ey) * np.sin(eh)
        bumper = along - 0.5 * (bt.length + bt.length[:, :1])
        scripted &= np.where(bt.lc_gap, (bumper >= bt.lc_lo) & (bumper <= bt.lc_hi), True)
    mobil = free & bt.mobil & ~scripted & (step % MOBIL_EVERY_STEPS == 0)
    candidates = []
    if scripted.any():
        candidates.append((scripted, bt.lc_target))
    if mobil.any():
        for side in (bt.row_left, bt.row_right):
            target = side[st["row"]]
            candidates.append((mobil & (target >= 0), target))
    best_gain = np.full(st["v"].shape, -np.inf)
    best = {k: np.zeros_like(st["v"]) for k in ("s", "lat")}
    best_row = np.full(st["row"].shape, -1)
    for mask, target in candidates:
        if not mask.any():
            continue
        gain, s_t, lat = _evaluate_change(bt, st, pose, target, mask, acc, v0, objects)
        need = np.where(mask & bt.mobil & ~(bt.lc_target >= 0), MOBIL_THRESHOLD_MPS2, -np.inf)
        ok = mask & (gain > need) & (gain > best_gain)
        best_gain = np.where(ok, gain, best_gain)
        best_row = np.where(ok, target, best_row)
        best["s"], best["lat"] = np.where(ok, s_t, best["s"]), np.where(ok, lat, best["lat"])
    go = best_row >= 0
    if not go.any():
        return
    st["lc_from"] = np.where(go, st["row"], st["lc_from"])
    st["lc_ds"] = np.where(go, st["s"] - best["s"], st["lc_ds"])
    st["row"] = np.where(go, best_row, st["row"])
    st["s"] = np.where(go, best["s"], st["s"])
    st["d0"] = np.where(go, best["lat"] - bt.lateral, st["d0"])
    st["lc_t0"] = np.where(go, step, st["lc_t0"])
    st["lc_done"] |= go & (bt.lc_target >= 0)


def _evaluate_change(bt, st: dict, pose: dict, target: np.ndarray, mask: np.ndarray,
                     acc: np.ndarray, v0: np.ndarray, objects: types.Trajectory):
    """MOBIL for vehicles ``mask`` towards path rows ``target``: (gain, arc there, lateral there).

    gain = own acceleration gain minus politeness x the new follower's braking; -inf where
    unsafe (the new follower would brake harder than its driver's safe limit, or either gap
    is below the minimum).
    """
    b, f = st["v"].shape
    rows = np.where(mask, target, st["row"])
    s_t, lat, _, _ = bt.paths.project(rows.reshape(-1), pose["x"].reshape(-1), pose["y"].reshape(-1),
                                      st["s"].reshape(-1))
    s_t, lat = s_t.reshape(b, f), lat.reshape(b, f)
    own = np.broadcast_to(np.arange(f)[None, :], (b, f))
    look = np.full((b, f), 150.0)
    lead = paths_lib.corridor_leaders(bt.paths, rows, s_t, bt.length, bt.width, look, mask, objects, exclude=own)
    new_acc = idm_accel(st["v"], lead.gap_m, lead.speed_mps, v0, bt.headway, bt.s0, bt.a, bt.b)
    # the new follower: the nearest vehicle behind on the target path
    i, j = np.nonzero(mask)
    gain = np.full((b, f), -np.inf)
    if len(i) == 0:
        return gain, s_t, lat
    rr = rows[i, j]
    ox, oy = pose["x"][i], pose["y"][i]  # (M, F) every vehicle of that world
    guess = s_t[i, j][:, None] + (ox - pose["x"][i, j][:, None]) * np.cos(pose["heading"][i, j])[:, None] \
        + (oy - pose["y"][i, j][:, None]) * np.sin(pose["heading"][i, j])[:, None]
    so, lo, _, _ = bt.paths.project(np.repeat(rr, f), ox.reshape(-1), oy.reshape(-1), guess.reshape(-1))
    so, lo = so.reshape(-1, f), lo.reshape(-1, f)
    vis = objects.valid[i, :f].copy()
    vis[:, 0] |= ~bt.lc_gap[i, j]  # the (ghost) ego counts as a follower, except for a cut-in
    vis[np.arange(len(i)), j] = False
    behind = vis & (np.abs(lo) < LANE_HALF_WIDTH_M) & (so < s_t[i, j][:, None])
    so_b = np.where(behind, so, -np.inf)
    k = np.argmax(so_b, axis=1)
    has = np.isfinite(so_b[np.arange(len(i)), k])
    fg = np.where(has, s_t[i, j] - 0.5 * bt.length[i, j] - (so_b[np.arange(len(i)), k] + 0.5 * bt.length[i, k]),
                  np.inf)
    vf = st["v"][i, k]
    f_acc = np.where(has, idm_accel(vf, fg, st["v"][i, j], np.maximum(vf, 5.0), bt.headway[i, k], bt.s0[i, k],
                                    bt.a[i, k], bt.b[i, k]), 0.0)
    safe = (f_acc > -bt.b_safe[i, j]) & (fg > 1.0) & (lead.gap_m[i, j] > bt.s0[i, j])
    g = new_acc[i, j] - acc[i, j] + bt.politeness[i, j] * np.minimum(f_acc, 0.0)
    gain[i, j] = np.where(safe, g, -np.inf)
    return gain, s_t, lat


def walk(bt, u: np.ndarray, started: np.ndarray, pose: dict, active: np.ndarray, vis: np.ndarray,
          st: dict, step: int) -> tuple[np.ndarray, np.ndarray]:
    """Pedestrians advance; at the gate they wait for the signal, a gap in traffic, the ego."""
    if bt.p == 0:
        return u, started
    at_gate = ~started & (u >= bt.ped_gate - 1e-6)
    may = at_gate & bt.ped_may[:, :, step] & bt.ped_exists
    if may.any():
        cx, cy = bt.ped_cross[..., 0], bt.ped_cross[..., 1]  # (B, P)
        dx = cx[:, :, None] - pose["x"][:, None, :]
        dy = cy[:, :, None] - pose["y"][:, None, :]
        h = pose["heading"][:, None, :]
        along = dx * np.cos(h) + dy * np.sin(h)
        across = np.abs(-dx * np.sin(h) + dy * np.cos(h))
        arrive = along / np.maximum(np.hypot(pose["vx"], pose["vy"])[:, None, :], 0.3)
        coming = vis[:, None, :] & (along > -3.0) & (across < 8.0) & (arrive < PED_GAP_S)
        may &= ~(bt.ped_gap & coming.any(-1))
        trig = np.isfinite(bt.ped_trigger)  # the ego's front this close to the crossing point
        ego_front = np.hypot(dx[..., 0], dy[..., 0]) - 0.5 * bt.length[:, None, 0]
        may &= ~trig | ((along[..., 0] > -2.0) & (ego_front <= bt.ped_trigger))
    started = started | may
    limit = np.where(started, bt.ped_total, bt.ped_gate)
    u = np.minimum(u + bt.ped_speed * DT_S, np.maximum(limit, u))
    return u, started

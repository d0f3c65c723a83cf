"""The arrays of a batch of traffic worlds: paths, drivers, lights, right of way, people.

`Batch(worlds)` turns B `traffic.World` specs into padded arrays (B worlds x F vehicle slots,
slot 0 the ego; P pedestrians; S static objects) and the stacked lane-graph paths every
vehicle may drive (`paths.BatchedPaths`, one row per world and path), with each path's
anticipated speed limit, its connector stops' lights and the right-of-way relations between
the vehicles' paths (`conflicts`). Nothing here changes after construction.
"""

from __future__ import annotations

import math

import numpy as np

from r2lpl.sim import geometry
from r2lpl.sim import maps as maps_lib
from r2lpl.sim import metric_maps
from r2lpl.sim import paths as paths_lib
from r2lpl.sim import types
from r2lpl.sim.synthetic import conflicts as conflicts_lib

DT_S = 0.1
ANTICIPATION_DECEL_MPS2 = 1.5  # [m/s^2] drivers slow for a lower limit ahead at this rate
PED_MIN_GREEN_S = 6.0  # [s] at signals pedestrians start only with this much green left


_path_cache: dict[tuple, tuple] = {}


def _build_path(road: maps_lib.RoadMap, spec) -> tuple:
    """(SinglePath, reference, {lane: start arc}, v_allow (P,)) of a path, cached by lanes."""
    key = (id(road), tuple(spec.lanes)) if spec.reference is None else None
    if key is not None and key in _path_cache and _path_cache[key][0] is road:
        return _path_cache[key][1]
    ref = spec.reference if spec.reference is not None else road.reference_path(spec.lanes)
    single = paths_lib.path_from_reference(road, ref)
    starts: dict[int, float] = {}
    change = np.r_[0, np.flatnonzero(np.diff(ref.lane_index) != 0) + 1]
    for i in change:
        starts.setdefault(int(ref.lane_index[i]), float(ref.s[i]))
    limit = metric_maps.metric_speed_limit(road)[single.lane]
    limit = np.where(np.isfinite(limit) & (limit > 0), limit, 10.0)
    allow = limit.astype(np.float64).copy()
    for k in range(len(allow) - 2, -1, -1):  # slow in time for a lower limit ahead
        reach = 2.0 * ANTICIPATION_DECEL_MPS2 * paths_lib.PATH_SPACING_M
        allow[k] = min(allow[k], math.sqrt(allow[k + 1] ** 2 + reach))
    out = (single, ref, starts, allow)
    if key is not None:
        if len(_path_cache) > 4096:
            _path_cache.clear()
        _path_cache[key] = (road, out)
    return out


class Batch:
    """Static arrays of B worlds: paths, drivers, lights, conflicts, pedestrians, statics."""

    def __init__(self, worlds: list):
        self.worlds = worlds
        b = self.nb = len(worlds)
        self.t = worlds[0].num_steps
        assert all(w.num_steps == self.t for w in worlds), "one batch, one scenario length"
        singles, roads, self.refs, self.allow = [], [], [], []
        self.row0 = np.zeros(b, np.int64)
        starts = []
        for i, w in enumerate(worlds):
            self.row0[i] = len(singles)
            for spec in w.paths:
                single, ref, st, allow = _build_path(w.road, spec)
                singles.append(single), roads.append(w.road), self.refs.append(ref)
                self.allow.append(allow), starts.append(st)
        self.paths = paths_lib.stack_paths(singles, roads)
        p = self.paths.num_points
        self.v_allow = np.stack([np.pad(a, (0, p - len(a)), mode="edge") for a in self.allow])
        nrow = len(singles)
        self.row_left = np.full(nrow, -1)
        self.row_right = np.full(nrow, -1)
        for i, w in enumerate(worlds):
            for k, spec in enumerate(w.paths):
                if spec.left >= 0:
                    self.row_left[self.row0[i] + k] = self.row0[i] + spec.left
                if spec.right >= 0:
                    self.row_right[self.row0[i] + k] = self.row0[i] + spec.right

        # vehicles: slot 0 the ego, then the world's vehicles
        f = self.f = 1 + max(len(w.vehicles) for w in worlds)
        fields = {k: np.zeros((b, f)) for k in (
            "s", "v", "length", "width", "v_factor", "v_max", "headway", "s0", "a", "b", "b_max", "gap_s",
            "reaction", "politeness", "b_safe", "lc_steps", "lateral", "stop_s", "lc_lo", "lc_hi")}
        ints = {k: np.zeros((b, f), np.int64) for k in ("row", "spawn", "stop_release", "lc_target", "lc_earliest")}
        bools = {k: np.zeros((b, f), bool) for k in ("exists", "mobil", "yields_to_ego", "lc_gap")}
        self.category = np.full((b, f), int(types.ObjectCategory.VEHICLE), np.int8)
        self.cap = np.full((b, f, self.t), np.inf)
        self.ids: list[list[str]] = []
        for i, w in enumerate(worlds):
            self.ids.append(["ego"] + [v.track_id for v in w.vehicles])
            for j, v in enumerate([w.ego] + w.vehicles):
                d = v.driver
                ints["row"][i, j] = self.row0[i] + v.path
                ints["spawn"][i, j] = v.spawn_step
                ints["stop_release"][i, j] = v.stop_release_step
                bools["exists"][i, j] = True
                bools["mobil"][i, j] = d.mobil
                bools["yields_to_ego"][i, j] = d.yields_to_ego
                for k, val in (("s", v.s_m), ("v", v.speed_mps), ("length", v.length_m), ("width", v.width_m),
                               ("v_factor", d.desired_speed_factor), ("v_max", d.max_speed_mps),
                               ("headway", d.headway_s), ("s0", d.min_gap_m), ("a", d.accel_mps2),
                               ("b", d.decel_mps2), ("b_max", d.max_decel_mps2), ("gap_s", d.gap_acceptance_s),
                               ("reaction", d.reaction_s / DT_S), ("politeness", d.politeness),
                               ("b_safe", d.safe_decel_mps2), ("lc_steps", d.lane_change_s / DT_S),
                               ("lateral", v.lateral_m), ("stop_s", v.stop_s_m)):
                    fields[k][i, j] = val
                self.category[i, j] = v.category
                if v.speed_cap_mps is not None:
                    self.cap[i, j] = v.speed_cap_mps
                lc = v.lane_change
                ints["lc_target"][i, j] = -1 if lc is None else self.row0[i] + lc.target
                if lc is not None:
                    ints["lc_earliest"][i, j] = lc.earliest_step
                    if lc.ego_gap_m is not None:
                        bools["lc_gap"][i, j] = True
                        fields["lc_lo"][i, j], fields["lc_hi"][i, j] = lc.ego_gap_m
        for d in (fields, ints, bools):
            for k, val in d.items():
                setattr(self, k, val)
        self.a = np.maximum(self.a, 0.1)
        self.b = np.maximum(self.b, 0.1)
        self.category[:, 0] = int(types.ObjectCategory.EGO)

        # lights: per world the connectors with a light, per row the light of each connector stop
        k = max([len(w.lights) for w in worlds] + [1])
        self.light_lanes = np.full((b, k), -1, np.int64)
        self.light_states = np.zeros((b, k, self.t), np.int8)
        for i, w in enumerate(worlds):
            for j, (lane_id, states) in enumerate(sorted(w.lights.items())):
                self.light_lanes[i, j] = w.road.lane_index[lane_id]
                self.light_states[i, j] = states
        self.world_of_row = np.repeat(np.arange(b), [len(w.paths) for w in worlds])
        self.stop_light = self._stop_light_index()

        # right of way: (b, f, g, row_f, row_g, S_f, S_g, stop_f) where f yields to g
        self._build_conflicts(starts)
        self._build_pedestrians()
        self._build_statics()

    def _stop_light_index(self) -> np.ndarray:
        """(R, C) index into the row's world's light list of each connector stop, -1 none."""
        lanes = self.light_lanes[self.world_of_row]  # (R, K)
        stop = self.paths.stop_lane  # (R, C)
        eq = (stop[..., None] == lanes[:, None, :]) & (stop[..., None] >= 0)
        return np.where(eq.any(-1), eq.argmax(-1), -1)

    def _build_conflicts(self, starts: list[dict[int, float]]) -> None:
        cols = {k: [] for k in ("b", "f", "g", "row_f", "row_g", "s_f", "s_g", "stop_f")}
        for i, w in enumerate(self.worlds):
            table = conflicts_lib.lane_conflicts(w.layout, w.road)
            base = self.row0[i]
            rel = conflicts_lib.path_conflicts(starts[base:base + len(w.paths)], table)
            if not rel:
                continue
            by_pair: dict[tuple[int, int], list] = {}
            for c in rel:
                by_pair.setdefault((c.i, c.j), []).append(c)
            reach = [self._reachable_paths(w, v) for v in [w.ego] + w.vehicles]
            for fi, pf in enumerate(reach):
                for gi, pg in enumerate(reach):
                    if fi == gi:
                        continue
                    for a in pf:
                        for c_ in pg:
                            for c in by_pair.get((a, c_), ()):
                                for k, val in (("b", i), ("f", fi), ("g", gi), ("row_f", base + a),
                                               ("row_g", base + c_), ("s_f", c.s_i), ("s_g", c.s_j),
                                               ("stop_f", c.stop_i)):
                                    cols[k].append(val)
        self.conf = {k: np.array(v, dtype=np.float64 if k.startswith(("s_", "stop")) else np.int64)
                     for k, v in cols.items()}

    @staticmethod
    def _reachable_paths(w, v) -> set[int]:
        out = {v.path}
        if v.lane_change is not None:
            out.add(v.lane_change.target)
        if v.driver.mobil:
            todo = [v.path]
            while todo:
                p = todo.pop()
                for q in (w.paths[p].left, w.paths[p].right):
                    if q >= 0 and q not in out:
                        out.add(q)
                        todo.append(q)
        return out

    def _build_pedestrians(self) -> None:
        b, t = self.nb, self.t
        p = self.p = max([len(w.pedestrians) for w in self.worlds] + [0])
        wmax = max([len(x.waypoints) for w in self.worlds for x in w.pedestrians] + [2])
        self.ped_exists = np.zeros((b, p), bool)
        self.ped_wp = np.zeros((b, p, wmax, 2))
        self.ped_arc = np.full((b, p, wmax), np.inf)
        self.ped_total = np.zeros((b, p))
        self.ped_gate = np.zeros((b, p))
        self.ped_speed = np.zeros((b, p))
        self.ped_may = np.zeros((b, p, t), bool)
        self.ped_gap = np.zeros((b, p), bool)
        self.ped_trigger = np.full((b, p), np.nan)
        self.ped_cross = np.zeros((b, p, 2))
        self.ped_size = np.zeros((b, p, 2))
        self.ped_cat = np.full((b, p), int(types.ObjectCategory.PEDESTRIAN), np.int8)
        self.ped_ids = []
        steps = np.arange(t)
        green_left = int(round(PED_MIN_GREEN_S / DT_S))
        for i, w in enumerate(self.worlds):
            self.ped_ids.append([x.track_id for x in w.pedestrians])
            for j, x in enumerate(w.pedestrians):
                wp = np.asarray(x.waypoints, np.float64)
                arc = geometry.arc_length(wp)
                self.ped_exists[i, j] = True
                self.ped_wp[i, j, :len(wp)] = wp
                self.ped_wp[i, j, len(wp):] = wp[-1]
                self.ped_arc[i, j, :len(wp)] = arc
                self.ped_total[i, j] = arc[-1]
                self.ped_gate[i, j] = arc[x.gate]
                self.ped_speed[i, j] = x.speed_mps
                may = steps >= x.start_step
                if x.signal_group is not None:
                    green = np.zeros(t, bool)
                    for cid in w.layout.signals[x.signal_group]:
                        if cid in w.lights:
                            green = w.lights[cid] == types.TrafficLight.GREEN
                            break
                    ahead = np.r_[green[green_left:], np.zeros(green_left, bool)]
                    may &= green & ahead
                self.ped_may[i, j] = may
                self.ped_gap[i, j] = x.wait_for_gap
                self.ped_trigger[i, j] = x.ego_trigger_m
                cross = wp[min(x.gate + 1, len(wp) - 1)] if x.crossing_point is None else x.crossing_point
                self.ped_cross[i, j] = cross
                self.ped_size[i, j] = (x.length_m, x.width_m)
                self.ped_cat[i, j] = x.category

    def _build_statics(self) -> None:
        b = self.nb
        s = self.s_n = max([len(w.statics) for w in self.worlds] + [0])
        self.st = {k: np.zeros((b, s)) for k in ("x", "y", "heading", "length", "width")}
        self.st_exists = np.zeros((b, s), bool)
        self.st_cat = np.zeros((b, s), np.int8)
        self.st_ids = []
        for i, w in enumerate(self.worlds):
            self.st_ids.append([x.track_id for x in w.statics])
            for j, x in enumerate(w.statics):
                for k, val in (("x", x.x), ("y", x.y), ("heading", x.heading), ("length", x.length_m),
                               ("width", x.width_m)):
                    self.st[k][i, j] = val
                self.st_exists[i, j] = True
                self.st_cat[i, j] = x.category

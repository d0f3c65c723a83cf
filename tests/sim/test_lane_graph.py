"""The importers' lane-graph inference (spatial index) against the all-pairs rule it replaced.

``reference_*`` below are the earlier implementations, kept verbatim as the specification: every
lane pair tested, a union-find for roadblocks. The indexed versions must give the same graph on
the hand-made fixtures, the importer fixtures, random maps and the real logs (skipped where absent).
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from r2lpl.sim import geometry, types
from r2lpl.sim.importers import av2, scenarionet
from r2lpl.sim.importers import lanes as lanes_lib

import importer_fixtures as fx
from real_data import REAL_DATA


# ------------------------------------------------------------------ the all-pairs reference
def reference_infer_lane_graph(lanes, max_gap_m=1.5, max_heading_diff_rad=np.radians(30.0)):
    starts = np.array([ln.centerline[0] for ln in lanes])  # (L, 2)
    ends = np.array([ln.centerline[-1] for ln in lanes])
    h = np.array([lanes_lib.heading_at_ends(ln.centerline) for ln in lanes])  # (L, 2) start, end
    gap = np.hypot(*(ends[:, None, :] - starts[None, :, :]).transpose(2, 0, 1))  # (A, B)
    ok = (gap <= max_gap_m) & (lanes_lib.angle_diff(h[:, None, 1], h[None, :, 0]) <= max_heading_diff_rad)
    np.fill_diagonal(ok, False)
    ids = [ln.lane_id for ln in lanes]
    return [dataclasses.replace(ln, successors=[ids[b] for b in np.flatnonzero(ok[i])],
                                predecessors=[ids[a] for a in np.flatnonzero(ok[:, i])])
            for i, ln in enumerate(lanes)]


def reference_infer_neighbours(lanes, min_offset_m=2.0, max_offset_m=5.0, max_heading_diff_rad=np.radians(15.0)):
    cand = [i for i, ln in enumerate(lanes) if ln.kind == "lane"]
    out = list(lanes)
    for i in cand:
        line = lanes[i].centerline
        mid = geometry.resample_by_count(line, 3)[1:2]  # (1, 2) point at half the arc length
        h_mid = lanes_lib.project_to_polyline(mid, line)[1][0]
        best = {"left": (np.inf, None), "right": (np.inf, None)}
        for j in cand:
            other = lanes[j].centerline
            if j == i or np.min(np.hypot(*(other - mid).T)) > max_offset_m + 50.0:
                continue
            dist, head, lat = (v[0] for v in lanes_lib.project_to_polyline(mid, other))
            near_end = min(np.hypot(*(other[0] - mid[0])), np.hypot(*(other[-1] - mid[0])))
            if not (min_offset_m <= dist <= max_offset_m) or near_end <= dist + 1e-6:
                continue
            if lanes_lib.angle_diff(head, h_mid) > max_heading_diff_rad:
                continue
            side = "right" if lat > 0 else "left"
            if dist < best[side][0]:
                best[side] = (dist, lanes[j].lane_id)
        out[i] = dataclasses.replace(lanes[i], left_neighbor=best["left"][1], right_neighbor=best["right"][1])
    return out


def reference_assign_roadblocks(lanes):
    parent = {ln.lane_id: ln.lane_id for ln in lanes}

    def find(a):
        while parent[a] != a:
            parent[a] = parent[parent[a]]
            a = parent[a]
        return a

    for ln in lanes:
        for n in (ln.left_neighbor, ln.right_neighbor):
            if n in parent:
                ra, rb = find(ln.lane_id), find(n)
                parent[max(ra, rb)] = min(ra, rb)
    return [dataclasses.replace(ln, roadblock_id=f"rb-{find(ln.lane_id)}") for ln in lanes]


# ------------------------------------------------------------------ helpers
def _graph(lanes):
    return [(ln.lane_id, ln.successors, ln.predecessors, ln.left_neighbor, ln.right_neighbor, ln.roadblock_id)
            for ln in lanes]


def _bare(lanes):
    """The lanes without any graph, as a source without connectivity gives them."""
    return [dataclasses.replace(ln, successors=[], predecessors=[], left_neighbor=None, right_neighbor=None,
                                roadblock_id="") for ln in lanes]


def assert_same_graph(lanes):
    """Inferred from scratch, and roadblocks over the given neighbours: both as the reference."""
    bare = _bare(lanes)
    new = lanes_lib.assign_roadblocks(lanes_lib.infer_neighbours(lanes_lib.infer_lane_graph(bare)))
    old = reference_assign_roadblocks(reference_infer_neighbours(reference_infer_lane_graph(bare)))
    assert _graph(new) == _graph(old)
    assert _graph(lanes_lib.assign_roadblocks(lanes)) == _graph(reference_assign_roadblocks(lanes))
    return new


def _lane(lane_id, pts, kind="lane"):
    return types.Lane(lane_id, kind, "", np.asarray(pts, float), np.zeros((0, 2)), np.zeros((0, 2)))


def _random_map(seed: int, num: int = 120) -> list[types.Lane]:
    """Parallel lane bundles, chained pieces and stray lanes, jittered so that near-ties occur."""
    rng = np.random.default_rng(seed)
    lanes = []
    for k in range(num):
        x0, y0 = rng.uniform(0, 150, 2)
        h = rng.choice([0.0, np.pi / 2, np.pi, -np.pi / 2]) + rng.normal(0, 0.1)
        n = int(rng.integers(2, 12))
        length = rng.uniform(5, 60)
        t = np.linspace(0, length, n)
        bend = rng.normal(0, 0.01)
        pts = np.stack([x0 + t * np.cos(h + bend * t), y0 + t * np.sin(h + bend * t)], 1)
        lanes.append(_lane(f"r{k}", pts, "lane" if rng.random() < 0.85 else "lane_connector"))
        if rng.random() < 0.5:  # a neighbour about a lane width to one side, maybe reversed
            off = rng.choice([-1, 1]) * rng.uniform(1.5, 5.5)
            side = pts + off * np.array([-np.sin(h), np.cos(h)])
            lanes.append(_lane(f"s{k}", side[::-1] if rng.random() < 0.2 else side))
        if rng.random() < 0.5:  # a successor starting near this lane's end
            d = pts[-1] - pts[-2]
            nxt = pts[-1] + rng.normal(0, 0.8, 2) + np.outer(np.linspace(0, 20, 4), d / np.linalg.norm(d))
            lanes.append(_lane(f"t{k}", nxt))
    return lanes


# ------------------------------------------------------------------ the comparisons
def test_hand_made_fixtures_give_the_reference_graph():
    assert_same_graph([_lane("a", [[0, 0], [10, 0]]), _lane("b", [[11, 0], [20, 0]]),
                       _lane("c", [[10, 0.5], [10, 10]]), _lane("d", [[13, 0], [20, 0]])])
    lanes = assert_same_graph([_lane("mid", [[0, 0], [30, 0]]), _lane("left", [[0, 3.5], [30, 3.5]]),
                               _lane("oncoming", [[30, -3.5], [0, -3.5]])])
    assert lanes[0].left_neighbor == "left"
    # a long segment whose vertices are all > 55 m from the midpoint is no neighbour (the rule's prefilter)
    far = assert_same_graph([_lane("m", [[0, 0], [20, 0]]), _lane("far", [[-100, 3], [200, 3]])])
    assert far[0].left_neighbor is None
    # (the all-pairs rule failed on a map without lanes; the indexed one returns none)
    assert lanes_lib.assign_roadblocks(lanes_lib.infer_neighbours(lanes_lib.infer_lane_graph([]))) == []


@pytest.mark.parametrize("seed", range(6))
def test_random_maps_give_the_reference_graph(seed):
    lanes = assert_same_graph(_random_map(seed))
    assert sum(bool(ln.successors) for ln in lanes) and sum(ln.left_neighbor is not None for ln in lanes)


def test_grid_with_exact_ties_gives_the_reference_graph():
    """Equal lanes at exactly equal offsets on both sides and chained end to end."""
    t = np.linspace(0, 40, 5)
    lanes = [_lane(f"g{r}-{p}", np.stack([t + 40 * p, np.full(5, 3.5 * r)], 1)) for r in range(5) for p in range(4)]
    lanes += [_lane(f"dup{r}", np.stack([t, np.full(5, 3.5 * r)], 1)) for r in range(5)]  # duplicates of column 0
    assert_same_graph(lanes)


def test_importer_fixture_maps_give_the_reference_graph(tmp_path):
    nu, rejected = scenarionet.import_scenarionet([fx.write_pickle(tmp_path, fx.scenarionet_dict())])
    assert rejected == []
    folder = fx.forecasting_folder(tmp_path / "av2")
    av, rejected = av2.import_av2([folder])
    assert rejected == []
    for m in [*nu.maps.values(), *av.maps.values()]:
        assert_same_graph(m.lanes)


@pytest.mark.parametrize("source", ["av2", "nuscenes"])
def test_real_log_maps_give_the_reference_graph(source):
    path = REAL_DATA / source
    if not path.exists():
        pytest.skip(f"real sample logs not found at {path} (they are not part of the repository)")
    scenario_set, rejected = (av2.import_av2 if source == "av2" else scenarionet.import_scenarionet)([path])
    assert scenario_set.maps
    for m in scenario_set.maps.values():
        lanes = assert_same_graph(m.lanes)
        if source == "nuscenes":  # the importer itself inferred this graph
            assert _graph(lanes) == _graph(m.lanes)

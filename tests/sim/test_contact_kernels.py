"""The compiled pair loops of collisions.py (sim/contact_kernels.py) against the array code they
replace: the same pairs, contacts and TTCs to the last bit, on random crowded scenes."""

from __future__ import annotations

import numpy as np
import pytest

from r2lpl.sim import collisions, types

V = types.ObjectCategory


def crowded_scene(seed: int, num_rows: int = 24, num_obj: int = 14, num_steps: int = 30, shared: bool = True
                  ) -> tuple[collisions.EgoBoxes, collisions.ObjectBoxes]:
    """Egos and objects moving in a 30 m square (cones among them, some steps invalid), dense
    enough that many pairs touch and many TTC projections hit."""
    rng = np.random.default_rng(seed)
    t = 0.1 * np.arange(num_steps)

    def movers(shape):
        heading = rng.uniform(-np.pi, np.pi, shape)[..., None] + rng.normal(0.0, 0.05, shape + (num_steps,))
        speed = rng.choice([0.0, 0.03, 3.0, 8.0], shape)[..., None] * np.ones(num_steps)
        x = rng.uniform(0.0, 30.0, shape)[..., None] + np.cumsum(0.1 * speed * np.cos(heading), -1)
        y = rng.uniform(0.0, 30.0, shape)[..., None] + np.cumsum(0.1 * speed * np.sin(heading), -1)
        return x, y, heading, speed

    ex, ey, eh, es = movers((num_rows,))
    ego = collisions.EgoBoxes(ex, ey, eh, np.full(ex.shape, types.EGO.length_m), np.full(ex.shape, types.EGO.width_m),
                              es * rng.choice([1.0, -1.0], (num_rows, 1)), rng.uniform(size=ex.shape) > 0.05)
    rows = 1 if shared else num_rows
    ox, oy, oh, os_ = movers((rows, num_obj))
    cat = rng.choice([V.VEHICLE, V.PEDESTRIAN, V.BICYCLE, V.TRAFFIC_CONE, V.EGO], (rows, num_obj))
    size = np.where((cat == V.PEDESTRIAN)[..., None], 0.7, rng.uniform(1.0, 5.0, (rows, num_obj, 1)))
    obj = collisions.ObjectBoxes(ox, oy, oh, size * np.ones(num_steps), 0.5 * size * np.ones(num_steps),
                                 os_ * np.cos(oh), os_ * np.sin(oh),
                                 (rng.uniform(size=ox.shape) > 0.05) & (cat != V.EGO)[..., None], cat)
    assert t.shape == (num_steps,)
    return ego, obj


def lane_context(b: np.ndarray, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """A deterministic stand-in for the map: off one lane / in a junction by (row, step)."""
    return (b + t) % 3 == 0, (b * t) % 5 == 1


@pytest.mark.parametrize("shared", [True, False])
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_compiled_collisions_and_ttc_equal_the_array_code_to_the_bit(seed, shared) -> None:
    ego, obj = crowded_scene(seed, shared=shared)
    horizon = collisions.TTC_HORIZON_S if seed else 1.0  # the scorer's shorter horizon too
    fast = collisions.candidate_pairs(ego, obj, horizon, swept=True)
    ref = collisions.candidate_pairs(ego, obj, horizon, swept=True, compiled=False)
    for name in ("flat", "ef", "of", "dx", "dy"):
        assert np.array_equal(getattr(fast, name), getattr(ref, name)), name
    col = collisions.find_collisions(ego, obj, lane_context, ref)
    col_ref = collisions.find_collisions(ego, obj, lane_context, ref, compiled=False)
    for name in ("b", "n", "t", "kind", "at_fault", "category", "first_contact", "overlap"):
        assert np.array_equal(getattr(col, name), getattr(col_ref, name)), name
    ttc = collisions.time_to_collision(ego, obj, col_ref, lane_context, ref, horizon)
    ttc_ref = collisions.time_to_collision(ego, obj, col_ref, lane_context, ref, horizon, compiled=False)
    assert ttc.tobytes() == ttc_ref.tobytes()
    # the scenes exercise every branch: contacts, at-fault ones, and finite TTCs above zero
    assert len(col_ref.b) > 5 and col_ref.at_fault.any()
    assert ((ttc_ref > 0) & np.isfinite(ttc_ref)).sum() > 10


@pytest.mark.parametrize("compiled", [True, False])
def test_ttc_with_a_bound_keeps_the_verdict_and_asks_the_map_less(compiled) -> None:
    ego, obj = crowded_scene(4, num_rows=40)
    pairs = collisions.candidate_pairs(ego, obj, 0.9, swept=True)
    col = collisions.find_collisions(ego, obj, lane_context, pairs)
    asked = {"full": 0, "bound": 0}

    def counting(name):
        def ctx(b, t):
            asked[name] += len(b)
            return lane_context(b, t)
        return ctx

    full = collisions.time_to_collision(ego, obj, col, counting("full"), pairs, 0.9, compiled=compiled)
    bound = collisions.time_to_collision(ego, obj, col, counting("bound"), pairs, 0.9, compiled=compiled,
                                         bound_s=collisions.LEAST_MIN_TTC_S)
    verdict = collisions.ttc_within_bound(full, ego.valid)
    assert np.array_equal(collisions.ttc_within_bound(bound, ego.valid), verdict)
    assert 0 < verdict.sum() < len(verdict)  # both verdicts occur
    assert asked["bound"] < asked["full"]
    assert np.all(bound >= full) and not verdict[np.any(bound != full, -1)].any()  # only failing rows read larger

"""Target retrieval (METHOD.md §5) on hand-built scenes and anchor libraries."""

from __future__ import annotations

import numpy as np
import pytest

import scenes
from r2lpl.model import anchors, targets
from r2lpl.sim import controller, maps, registry, runner, types
from r2lpl.sim import kernels as sim_kernels
from r2lpl.storage import schemas
from r2lpl.tasks import retrieve, retrieve_rollout

C = retrieve.RecoverabilityClass
R_AXLE = types.EGO.rear_axle_to_center_m
FRONT = types.EGO.front_from_rear_axle_m
TIMES = anchors.ANCHOR_TIMES_S


def profile(v0: float, accel: float, lateral_m: float = 0.0, turn_rad: float = 0.0) -> np.ndarray:
    """(20, 3) ego-frame anchor: speed v0 changing at ``accel`` (held at 0 once stopped), a
    smooth lateral shift reached at 3 s, or a constant-rate turn of ``turn_rad`` over 4 s."""
    t = TIMES
    if accel < 0:
        t_stop = v0 / -accel
        tt = np.minimum(t, t_stop)
    else:
        tt = t
    s = v0 * tt + 0.5 * accel * tt**2
    if turn_rad:
        h = turn_rad * t / t[-1]
        ds = np.diff(np.r_[0.0, s])
        x, y = np.cumsum(ds * np.cos(h)), np.cumsum(ds * np.sin(h))
        return np.stack([x, y, h], -1)
    u = np.clip(t / 3.0, 0.0, 1.0)
    y = lateral_m * (3 * u**2 - 2 * u**3)
    h = np.arctan2(np.gradient(y, t), np.maximum(np.gradient(s, t), 0.1))
    return np.stack([s, y, h], -1)


def fan_library(v0: float = 10.0) -> anchors.AnchorLibrary:
    """Stop + (decelerations x lateral shifts): anchor 1 + 3 i + j for accel i, shift j."""
    poses = [np.zeros((20, 3))]
    for a in (-6.0, -4.0, -3.0, -2.0, -1.0, 0.0, 1.0):
        for lat in (-3.5, 0.0, 3.5):
            poses.append(profile(v0, a, lat))
    return anchors.AnchorLibrary.create(np.stack(poses), 0, {"k": len(poses), "source": "test-fan"})


KEEP_SPEED = 1 + 3 * 5 + 1  # accel 0, no shift


@pytest.fixture(scope="module")
def road() -> maps.RoadMap:
    return maps.RoadMap(scenes.straight_map())


def log_state(scen: types.Scenario, step: int) -> np.ndarray:
    """The logged ego's rear-axle state at ``step`` (speed from the log, no acceleration)."""
    tr = scen.tracks
    x, y = controller.center_to_rear_axle(tr.x[0, step], tr.y[0, step], tr.heading[0, step])
    return np.array([x, y, tr.heading[0, step], np.hypot(tr.vx[0, step], tr.vy[0, step]), 0, 0, 0])


# ----------------------------------------------------------------------------- 1. classes


def dev(pos=0.0, head_deg=0.0, speed=0.0) -> retrieve.Deviation:
    return retrieve.Deviation(np.asarray(pos, float), np.deg2rad(np.asarray(head_deg, float)),
                              np.asarray(speed, float), np.zeros(np.shape(pos)))


@pytest.mark.parametrize("d, expected", [
    (dev(1.0, 15.0, 2.0), C.NEAR),
    (dev(1.0001), C.RECOVERABLE),
    (dev(0.0, 15.001), C.RECOVERABLE),
    (dev(0.0, 0.0, 2.0001), C.RECOVERABLE),
    (dev(5.0, 45.0, 30.0), C.RECOVERABLE),
    (dev(5.0001), C.FAR),
    (dev(0.0, 45.001), C.FAR),
    (dev(np.nan), C.FAR),
])
def test_deviation_classes_at_their_boundaries(d, expected) -> None:
    assert int(retrieve.deviation_class(d)) == expected


def test_deviation_classes_vectorised_and_the_deviation_itself(road) -> None:
    d = dev([0.5, 3.0, 9.0], [1.0, 30.0, 0.0], [0.0, 0.0, 0.0])
    assert retrieve.deviation_class(d).tolist() == [C.NEAR, C.RECOVERABLE, C.FAR]
    route = road.reference_path(["lane0"])
    ego = np.array([[23.0, 4.0, 0.3, 7.0, 0, 0, 0]])
    got = retrieve.state_deviation(ego, np.array([[20.0, 0.0, 0.0]]), np.array([10.0]), route)
    np.testing.assert_allclose([got.position_m[0], got.heading_rad[0], got.speed_mps[0], got.progress_m[0]],
                               [5.0, 0.3, 3.0, 3.0], atol=1e-9)


# ----------------------------------------------------------------------------- 2. preselection


def test_preselection_keeps_the_stop_anchor_and_drops_anchors_leaving_the_route(road) -> None:
    route = road.reference_path(["lane0"])  # lane 1 (y = 3.5) is drivable but not the route
    poses = np.stack([np.zeros((20, 3)),
                      profile(10.0, 0.0),  # 1 on the route
                      profile(10.0, 0.0, 3.5),  # 2 to the next lane: 3.5 m <= 6 m from the route
                      profile(10.0, 0.0, 7.0),  # 3 7 m off the route (and off the road)
                      profile(10.0, 0.0, -2.5),  # 4 within 6 m, but outside the drivable area (edge y = -1.75)
                      profile(1.5, 0.0, turn_rad=np.pi / 2),  # 5 turning away: 90 deg > 60 deg at 4 s
                      profile(2.5, 0.0, turn_rad=np.deg2rad(50))])  # 6 50 deg at 4 s (4.1 m left): kept
    lib = anchors.AnchorLibrary.create(poses, 0, {"source": "test"})
    ego = np.array([30.0, 0.0, 0.0])
    on_route = anchors.to_map_frame(lib.poses, ego)
    assert retrieve.preselect_anchors(on_route, route, road, 0).tolist() == [0, 1, 2, 6]
    # capped: the stop anchor plus the anchors nearest the route
    cfg = retrieve.RetrievalConfig(max_candidates=3)
    assert retrieve.preselect_anchors(on_route, route, road, 0, cfg).tolist() == [0, 1, 6]
    # an ego far off the road: nothing is compatible, the stop anchor stays
    off = anchors.to_map_frame(lib.poses, np.array([30.0, -20.0, 0.0]))
    assert retrieve.preselect_anchors(off, route, road, 0).tolist() == [0]


# ----------------------------------------------------------------------------- 4-5. signals and scores


def test_normalised_rule_score_is_min_max_over_the_valid_anchors() -> None:
    q = np.array([0.0, 0.2, 0.6, 0.4])
    np.testing.assert_allclose(retrieve.normalised_rule_score(q, q > 0), [0.0, 0.0, 1.0, 0.5])
    np.testing.assert_allclose(retrieve.normalised_rule_score(np.array([0.0, 0.3, 0.3]), q[:3] >= 0), [0, 1, 1])


def test_expert_consistency_is_one_on_the_log_and_decays_with_each_term(road) -> None:
    route = road.reference_path(["lane0"])
    ego = np.array([30.0, 0.0, 0.0, 10.0, 0, 0, 0])
    log = anchors.to_map_frame(profile(10.0, 0.0), ego[:3])
    shifted = log + np.array([0.0, 1.0, 0.0])  # 1 m to the left, same speed and heading
    slow = anchors.to_map_frame(profile(10.0, -2.0), ego[:3])
    cand = np.stack([log, shifted, slow])
    c_e, terms = retrieve.expert_consistency(cand, ego, log, np.ones(20, bool), ego[:3], route)
    np.testing.assert_allclose(c_e[0], 1.0)
    np.testing.assert_allclose(terms["shape_m"][1], 1.0, atol=1e-9)
    # only the first chord differs: from now to 1 m left of the log's first pose (2 m ahead)
    d_speed = (np.hypot(2.0, 1.0) - 2.0) / 0.2 / 20
    np.testing.assert_allclose(c_e[1], np.exp(-0.2 * 1.0 - 0.2 * d_speed), rtol=1e-9)
    assert c_e[2] < c_e[1] and terms["progress"][2] > 0.3 and terms["speed_mps"][2] > 1.0
    # no logged future: no consistency
    c0, _ = retrieve.expert_consistency(cand, ego, log, np.zeros(20, bool), ego[:3], route)
    assert (c0 == 0).all()


def test_compiled_shape_term_equals_the_array_hausdorff_to_the_bit() -> None:
    """sim.kernels.hausdorff_distances (c^E's d_H) against the array code it replaced, on random
    anchors and expert futures, NaN included."""
    rng = np.random.default_rng(0)
    for num_valid in (1, 7, 20):
        paths = rng.normal(0.0, 10.0, (50, num_valid, 3))
        ref = rng.normal(0.0, 10.0, (num_valid, 3))
        paths[3, 0, 1] = np.nan
        diff = np.linalg.norm(paths[:, :, None, :2] - ref[None, None, :, :2], axis=-1)  # (C, V, V)
        expected = np.maximum(diff.min(2).max(1), diff.min(1).max(1))
        out = np.empty(len(paths))
        sim_kernels.hausdorff_distances(paths, ref, out)
        assert out.tobytes() == expected.tobytes()
        assert np.isnan(out[3]) and np.isfinite(np.delete(out, 3)).all()


def test_target_scores_use_the_class_weights_and_the_near_log_gate() -> None:
    q = np.array([0.0, 0.5, 1.0, 0.75])
    c_ref = np.array([1.0, 0.5, 0.5, 0.5])
    c_e = np.array([1.0, 0.9, 0.6, 0.86])
    y, relaxed = retrieve.target_scores(q, c_ref, c_e, C.RECOVERABLE)
    np.testing.assert_allclose(y, [0.0, 0.65 * 0 + 0.3 * 0.5 + 0.05 * 0.9, 0.65 + 0.15 + 0.03,
                                   0.65 * 0.5 + 0.15 + 0.05 * 0.86])
    assert not relaxed
    # near: the best valid c^E is 0.9 (anchor 0 has Q = 0); 0.86 is within 0.05, 0.6 is not
    y, relaxed = retrieve.target_scores(q, c_ref, c_e, C.NEAR)
    assert (y > 0).tolist() == [False, True, False, True] and not relaxed
    # no valid anchor reaches 0.75: the margin alone gates (relaxed)
    y, relaxed = retrieve.target_scores(q, c_ref, c_e * 0.5, C.NEAR)
    assert (y > 0).tolist() == [False, True, False, True] and relaxed
    # far: c^E carries no weight
    y, _ = retrieve.target_scores(q, c_ref, c_e, C.FAR)
    np.testing.assert_allclose(y[2], 0.8 + 0.2 * 0.5)


def test_plan_consistency_is_one_at_the_policys_own_anchor_and_falls_with_distance() -> None:
    own = profile(10.0, 0.0)
    poses = np.stack([own, own + np.array([0.0, 1.0, 0.0]), own + np.array([0.0, 2.0, 0.0])])  # 0, 1, 2 m aside
    c_p = retrieve.plan_consistency(poses, own, retrieve.RetrievalConfig(plan_distance_scale_m=1.0))
    np.testing.assert_allclose(c_p, np.exp([0.0, -1.0, -2.0]))
    c_p2 = retrieve.plan_consistency(poses, own, retrieve.RetrievalConfig(plan_distance_scale_m=2.0))
    np.testing.assert_allclose(c_p2, np.exp([0.0, -0.5, -1.0]))


def test_plan_weight_mixes_c_p_into_the_positives_only_and_zero_keeps_y() -> None:
    y = np.array([0.0, 0.80, 0.78, 0.50])
    c_p = np.array([1.0, 0.1, 0.9, 1.0])
    assert retrieve.with_plan_consistency(y, c_p, retrieve.RetrievalConfig()) is y  # w_P = 0: METHOD.md
    mixed = retrieve.with_plan_consistency(y, c_p, retrieve.RetrievalConfig(plan_weight=0.1))
    np.testing.assert_allclose(mixed, [0.0, 0.9 * 0.80 + 0.01, 0.9 * 0.78 + 0.09, 0.9 * 0.50 + 0.1])
    # of the two near-equal corrections, the one nearer the policy's own plan is now the teacher;
    # the clearly worse one (0.50) stays behind; a zero (no valid anchor) stays zero
    assert int(np.argmax(mixed)) == 2 and mixed[3] < mixed[1] and mixed[0] == 0.0


def test_a_retrieved_teacher_moves_towards_the_policys_own_anchor_with_plan_weight(road) -> None:
    scen = scenes.straight_scenario("log", speed_mps=10.0)
    state = log_state(scen, 40) + np.array([0.0, 2.0, 0, 0, 0, 0, 0])  # 2 m beside the log: recoverable
    lib = fan_library()
    own = KEEP_SPEED  # the policy kept its speed in its lane
    scene = retrieve_rollout.restore_scene(scen, 40, state, road_map=road, policy_anchor=own)
    assert scene.policy_anchor == own
    no_plan = retrieve_rollout.restore_scene(scen, 40, state, road_map=road)
    assert no_plan.policy_anchor == -1
    method = retrieve.retrieve_target(scene, lib, retrieve.RetrievalConfig())
    plan = retrieve.retrieve_target(scene, lib, retrieve.RetrievalConfig(plan_weight=0.1))
    without_own = retrieve.retrieve_target(no_plan, lib, retrieve.RetrievalConfig(plan_weight=0.1))
    assert isinstance(method, retrieve.RetrievedTarget) and isinstance(plan, retrieve.RetrievedTarget)
    assert method.recoverability == C.RECOVERABLE
    # no recorded policy anchor: the METHOD.md target, bit for bit
    assert without_own.anchor_ids.tolist() == method.anchor_ids.tolist()
    assert without_own.scores.tobytes() == method.scores.tobytes()
    # the same positives, their scores mixed with c^P, and a teacher no farther from the own plan
    assert sorted(plan.anchor_ids.tolist()) == sorted(method.anchor_ids.tolist())
    by_id = dict(zip(method.anchor_ids.tolist(), method.scores.tolist()))
    c_p = retrieve.plan_consistency(lib.poses[plan.anchor_ids], lib.poses[own], retrieve.RetrievalConfig())
    np.testing.assert_allclose(plan.scores, 0.9 * np.array([by_id[i] for i in plan.anchor_ids.tolist()]) + 0.1 * c_p,
                               rtol=1e-6)
    # Q prefers speeding up by 1 m/s^2 (the next anchor, ~2.8 m ahead at 4 s); the own plan is a
    # close second, and with w_P = 0.1 it becomes the teacher
    assert method.teacher == 1 + 3 * 6 + 1 and method.anchor_ids[1] == own
    assert method.scores[1] > method.scores[0] - 0.1
    assert plan.teacher == own


# ----------------------------------------------------------------------------- whole retrieval


def test_a_frame_with_no_valid_anchor_is_discarded_and_counted(road) -> None:
    # a stopped car 1 m ahead of the ego's front at 10 m/s: every anchor (stop included) hits it
    state = log_state(scenes.straight_scenario("free"), 40)
    scen = scenes.straight_scenario("doomed", others=[dict(x=state[0] + FRONT + 1.0 + 2.25, y=0.0)])
    scene = retrieve_rollout.restore_scene(scen, 40, state, road_map=road)
    out = retrieve.retrieve_target(scene, fan_library(), retrieve.RetrievalConfig())
    assert isinstance(out, retrieve.Unrecoverable)
    assert out.reason == retrieve.NO_VALID_ANCHOR and out.num_preselected > 1
    assert out.detail == f"no anchor with Q > 0 among {out.num_preselected} preselected"
    ok_scene = retrieve_rollout.restore_scene(scenes.straight_scenario("free"), 40, state, road_map=road)
    ok = retrieve.retrieve_target(ok_scene, fan_library(), retrieve.RetrievalConfig())
    counts = retrieve_rollout.count_outcomes([out, ok, out])
    assert counts.mined == 3 and counts.retrieved == 1
    assert counts.unrecoverable == {retrieve.NO_VALID_ANCHOR: 2, retrieve.NO_EXPERT_FUTURE: 0,
                                    retrieve.LOW_BEST_SCORE: 0, retrieve.CLASS_NOT_RETRIEVED: 0}
    assert sum(counts.by_class.values()) == 1


def test_a_frame_whose_best_score_is_at_most_the_floor_is_dropped_and_counted(road) -> None:
    state = log_state(scenes.straight_scenario("free"), 40)
    scene = retrieve_rollout.restore_scene(scenes.straight_scenario("free"), 40, state, road_map=road)
    kept = retrieve.retrieve_target(scene, fan_library(), retrieve.RetrievalConfig(min_best_score=None))
    assert isinstance(kept, retrieve.RetrievedTarget)
    y_star = kept.best_score
    at_floor = retrieve.retrieve_target(scene, fan_library(), retrieve.RetrievalConfig(min_best_score=y_star))
    assert isinstance(at_floor, retrieve.Unrecoverable) and at_floor.reason == retrieve.LOW_BEST_SCORE
    assert at_floor.best_score == pytest.approx(y_star) and at_floor.num_preselected == kept.num_preselected
    below = retrieve.retrieve_target(scene, fan_library(), retrieve.RetrievalConfig(min_best_score=y_star - 1e-3))
    assert isinstance(below, retrieve.RetrievedTarget)
    assert retrieve.keeps_frame(0.16) and not retrieve.keeps_frame(0.15)  # the default floor, 0.15
    assert schemas.DISCARD_REASONS == retrieve.UNRECOVERABLE_REASONS  # the catalog view counts each
    counts = retrieve_rollout.count_outcomes([at_floor, below])
    assert counts.retrieved == 1 and counts.unrecoverable[retrieve.LOW_BEST_SCORE] == 1


@pytest.mark.parametrize("mode", ["r2", "road"])
def test_a_state_of_a_class_left_out_of_retrieve_classes_is_discarded_before_preselection(road, mode) -> None:
    scen = scenes.straight_scenario("log", speed_mps=10.0)
    on_log = retrieve_rollout.restore_scene(scen, 40, log_state(scen, 40), road_map=road)
    # 6 m behind the log on lane 1 (6.9 m away): far
    off_log = retrieve_rollout.restore_scene(scen, 40, log_state(scen, 40) + np.array([-6.0, 3.5, 0, 0, 0, 0, 0]),
                                             road_map=road)
    every = retrieve.RetrievalConfig(mode=mode)
    no_far = retrieve.RetrievalConfig(mode=mode, classes=("near", "recoverable"))
    assert isinstance(retrieve.retrieve_target(off_log, fan_library(), every), retrieve.RetrievedTarget)
    out = retrieve.retrieve_target(off_log, fan_library(), no_far)
    assert isinstance(out, retrieve.Unrecoverable) and out.reason == retrieve.CLASS_NOT_RETRIEVED
    assert out.recoverability == C.FAR and out.num_preselected == 0
    assert out.detail == "far state: not in classes ('near', 'recoverable')"
    near = retrieve.retrieve_target(on_log, fan_library(), no_far)
    assert isinstance(near, retrieve.RetrievedTarget) and near.recoverability == C.NEAR
    assert near.anchor_ids.tolist() == retrieve.retrieve_target(on_log, fan_library(), every).anchor_ids.tolist()
    counts = retrieve_rollout.count_outcomes([out, near])
    assert counts.retrieved == 1 and counts.unrecoverable[retrieve.CLASS_NOT_RETRIEVED] == 1
    assert schemas.DISCARD_REASONS == retrieve.UNRECOVERABLE_REASONS  # the catalog view counts each


def test_the_target_before_a_collision_brakes_or_swerves_and_is_feasible(road) -> None:
    # the ego keeps 10 m/s towards a car stopped 25 m ahead of its front: keeping speed hits it
    # within 4 s (40 m), braking at >= 2 m/s2 stops within 25 m
    scen = scenes.straight_scenario("pre-crash", speed_mps=10.0)
    step = 30
    state = log_state(scen, step)
    scen = scenes.straight_scenario("pre-crash", speed_mps=10.0,
                                    others=[dict(x=state[0] + FRONT + 25.0 + 2.25, y=0.0, speed=0.0)])
    lib = fan_library()
    scene = retrieve_rollout.restore_scene(scen, step, state, road_map=road)
    cfg = retrieve.RetrievalConfig()
    map_frame = anchors.to_map_frame(lib.poses, state[:3])
    keep = retrieve.rule_scores(scene, map_frame[[KEEP_SPEED]], cfg)
    assert keep.components["no_at_fault_collision"][0] == 0.0 and keep.q[0] == 0.0  # the policy's choice
    out = retrieve.retrieve_target(scene, lib, cfg)
    assert isinstance(out, retrieve.RetrievedTarget)
    assert KEEP_SPEED not in out.anchor_ids.tolist()
    teacher = retrieve.rule_scores(scene, map_frame[[out.teacher]], cfg)
    assert teacher.q[0] > 0 and teacher.components["no_at_fault_collision"][0] == 1.0
    assert out.best_q > 0  # Q among the preselected set (progress is normalised by its best)
    assert (out.scores > 0).all() and np.all(np.diff(out.scores) <= 0)
    # the log drives on at 10 m/s (through the car): the state is the log's, so near
    assert out.recoverability == C.NEAR
    # every stored anchor is feasible (Q > 0)
    q_all = retrieve.rule_scores(scene, map_frame[out.anchor_ids], cfg).q
    assert (q_all > 0).all()


def near_log_library(scen: types.Scenario) -> anchors.AnchorLibrary:
    """k-means over the scene's own logged futures (ego and the other car, many identical
    windows) and straight futures at 0.5 … 15 m/s with and without a lane shift."""
    fut = [profile(v, 0.0, lat) for v in np.arange(0.5, 15.01, 0.5) for lat in (0.0, 1.0, -1.0, 3.5)]
    own = anchors.scenario_futures(scen)
    return anchors.build_anchor_library(np.concatenate([own, np.stack(fut)]), k=24, seed=0, iterations=20)


def test_retrieval_with_the_perfect_controller_on_an_exact_log_is_near_and_follows_the_log(road) -> None:
    scen = scenes.straight_scenario("log", speed_mps=10.0, others=[dict(x=80.0, y=3.5, speed=9.0)])
    batch = runner.make_batch([scen], {"straight": road})
    result = runner.simulate(batch, registry.make_planner("log-replay"), runner.SimConfig(controller="perfect"))
    lib = near_log_library(scen)
    step = batch.start + 30
    outcomes, counts = retrieve_rollout.retrieve_mined(result, np.array([0]), np.array([step]), lib)
    out = outcomes[0]
    assert isinstance(out, retrieve.RetrievedTarget) and counts.retrieved == 1
    assert out.recoverability == C.NEAR and not out.near_gate_relaxed
    assert out.deviation.position_m < 1e-6 and out.deviation.speed_mps < 0.1
    scene = retrieve_rollout.restore_scene(batch, step, result.ego_states[0, step])
    expert, _ = scene.expert_at_anchor_times()
    log_future = anchors.to_ego_frame(expert, scene.expert_future[0])
    nearest = targets.nearest_anchors(log_future, lib, 1)[0]
    assert out.teacher == nearest
    assert targets.anchor_distances(log_future, lib.poses)[out.teacher] < 0.25  # k-means merges 10 m/s with neighbours


def test_road_mode_takes_the_anchors_nearest_the_re_anchored_log_without_a_q_filter(road) -> None:
    # the rollout ego on lane 1, 6 m behind the log (6.9 m away: far), yet RoaD's target is the
    # log's own motion, "keep speed", re-anchored there
    scen = scenes.straight_scenario("log", speed_mps=10.0)
    rollout = log_state(scen, 40) + np.array([-6.0, 3.5, 0, 0, 0, 0, 0])
    scene = retrieve_rollout.restore_scene(scen, 40, rollout, road_map=road)
    out = retrieve.retrieve_target(scene, fan_library(), retrieve.RetrievalConfig(mode="road", road_num_nearest=4))
    assert isinstance(out, retrieve.RetrievedTarget)
    assert out.recoverability == C.FAR and np.isnan(out.best_q)
    assert out.teacher == KEEP_SPEED and len(out.anchor_ids) == 4
    assert out.best_score == pytest.approx(np.exp(-targets.anchor_distances(profile(10.0, 0.0), fan_library().poses)[KEEP_SPEED]))


def test_bad_config_values_fail_with_one_line() -> None:
    with pytest.raises(ValueError, match="retrieval mode"):
        retrieve.RetrievalConfig(mode="nearest")
    with pytest.raises(ValueError, match="controller"):
        retrieve.RetrievalConfig(controller="perfect")
    with pytest.raises(ValueError, match="retrieval classes"):
        retrieve.RetrievalConfig(classes=("near", "nearby"))
    with pytest.raises(ValueError, match="retrieval classes"):
        retrieve.RetrievalConfig(classes=())


def test_road_mode_without_a_logged_future_is_unrecoverable(road) -> None:
    scen = scenes.straight_scenario("end", num_steps=60)
    last = scen.num_steps - 1
    scene = retrieve_rollout.restore_scene(scen, last, log_state(scen, last), road_map=road)
    assert scene.expert_valid.tolist() == [True] + [False] * 40  # padded past the log's end
    out = retrieve.retrieve_target(scene, fan_library(), retrieve.RetrievalConfig(mode="road"))
    assert isinstance(out, retrieve.Unrecoverable) and out.reason == retrieve.NO_EXPERT_FUTURE
    assert retrieve_rollout.count_outcomes([out]).unrecoverable[retrieve.NO_EXPERT_FUTURE] == 1

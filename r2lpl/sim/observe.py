"""What a policy saw in a non-reactive (NR) rollout, rebuilt from the batch's log and the
rollout's ego states: the ego box track (`ego_track_from_states`) and the very Observation of a
step (`observation_at`). NR objects are the log, so nothing else is needed (the retrieve stage
builds its training features from these, so training sees closed-loop features)."""

from __future__ import annotations

import dataclasses

import numpy as np

from r2lpl.sim import planners as planners_lib
from r2lpl.sim import runner as runner_lib
from r2lpl.sim import types


def ego_track_from_states(batch: runner_lib.SimBatch, ego_states: np.ndarray, known: np.ndarray) -> types.Trajectory:
    """(B, 1, T) ego box track as the runner builds it: the log up to ``start``, then boxes from
    the rollout's rear-axle states (B, T, 7) on the simulated steps ``known`` (B, T) holds."""
    ego = batch.log.map(lambda a: a[:, :1].copy())
    steps = np.arange(batch.num_steps)
    after = steps[None, :] > batch.start
    box = runner_lib.ego_box_from_state(np.nan_to_num(ego_states))
    for name, value in box.items():
        getattr(ego, name)[:, 0] = np.where(after, value, getattr(ego, name)[:, 0])
    ego.valid[:, 0] = np.where(after, known & (steps[None, :] < batch.end[:, None]), ego.valid[:, 0])
    return ego


def observation_at(batch: runner_lib.SimBatch, t: int, ego_states: np.ndarray, ego_track: types.Trajectory,
                   rows: np.ndarray | None = None, history_steps: int = runner_lib.HISTORY_STEPS
                   ) -> planners_lib.Observation:
    """The Observation the (non-privileged) policy saw at aligned step ``t`` of an NR rollout:
    ego state (B, 7) and box history from the rollout, objects' history from the log (ego slot
    invalid), lights, map and route of the batch; ``rows`` keeps a subset of the batch."""
    objects = dataclasses.replace(batch.log, valid=batch.log.valid.copy())
    objects.valid[:, 0] = False
    ego_hist = runner_lib._history(ego_track, t, history_steps)
    agents = runner_lib._history(objects, t, history_steps)
    active = t < batch.end - 1
    state = np.asarray(ego_states[:, t], np.float64)
    idx = np.arange(batch.size) if rows is None else np.asarray(rows, np.int64)
    pick = lambda a: a[idx]  # noqa: E731
    return planners_lib.Observation(
        step=t, active=active[idx], ego_state=state[idx], ego_history=ego_hist.map(pick), agents=agents.map(pick),
        categories=batch.categories[idx], maps=[batch.maps[i] for i in idx], routes=[batch.routes[i] for i in idx],
        route_lane_ids=[batch.scenarios[i].route_lane_ids for i in idx],
        traffic_lights=batch.light_states[idx][:, :, t], light_lanes=batch.light_lanes[idx], dt=batch.dt,
        scenario_ids=[batch.scenario_ids[i] for i in idx])

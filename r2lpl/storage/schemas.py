"""Arrow schemas of every table the pipeline writes to the store, by table name.

One file per (run, round, stage, table[, shard]): ``<run>/round=<r>/<stage>/<table>[-<shard>].parquet``.
The file holds only the columns below; ``run``, ``round``, ``shard`` and ``path`` are NOT stored
in the file: the catalog views derive them from the file's location (PATH_COLUMNS), so a file's
identity has one source of truth (where it lies) and a store can be moved whole.

Every field carries a ``doc`` entry in its metadata (see ``doc(table, column)``); the table
docstrings below say what one row is. METHOD.md sections are cited where a column comes from.
Storage depends on nothing else of ours, so the metric names are spelled here; a test checks
they agree with ``r2lpl.sim.evaluation.METRICS_SCHEMA``.
"""

from __future__ import annotations

import numpy as np
import pyarrow as pa

SCHEMA_VERSION = "1"
DOC_KEY = b"doc"

# The devkit's eight per-scenario metrics, in sim.metrics.METRIC_NAMES order (values in [0, 1]).
METRIC_NAMES = (
    "no_ego_at_fault_collisions", "drivable_area_compliance", "driving_direction_compliance",
    "ego_is_making_progress", "ego_progress_along_expert_route", "time_to_collision_within_bound",
    "speed_limit_compliance", "ego_is_comfortable",
)
REASONS = ("failure", "risk", "conflict")  # METHOD.md §4 event types, in primary-reason priority order
STATE_CLASSES = ("near", "recoverable", "far")  # METHOD.md §5.1 deviation classes
# targets.discard_reason values (tasks.retrieve.UNRECOVERABLE_REASONS; a test checks they agree)
DISCARD_REASONS = ("no_valid_anchor", "no_expert_future", "low_best_score", "class_not_retrieved")
TOP_ANCHORS = 32  # policy candidates recorded per rollout step (model.policy.PolicyOutput.top_index)


def _f(name: str, type_: pa.DataType, doc: str, nullable: bool = False) -> pa.Field:
    return pa.field(name, type_, nullable=nullable, metadata={DOC_KEY: doc.encode()})


def _schema(table: str, doc: str, fields: list[pa.Field]) -> pa.Schema:
    return pa.schema(fields, metadata={b"r2lpl.table": table.encode(), b"r2lpl.schema_version": SCHEMA_VERSION.encode(),
                                       DOC_KEY: doc.encode()})


# Columns the catalog views add from the file's location; file schemas must not use these names.
PATH_COLUMNS = pa.schema([
    _f("run", pa.string(), "Run id: the first folder of the file's path."),
    _f("round", pa.int32(), "ROCL round r: the hive folder round=<r> (0 = the pretrained base)."),
    _f("shard", pa.string(), "Shard of the file: the '-<shard>' suffix of its name; NULL if unsharded.", True),
])
PATH_COLUMN = _f("path", pa.string(), "The file, relative to the store root (joins artifacts.path).")


def _ids() -> list[pa.Field]:
    return [
        _f("scenario_id", pa.string(), "Scenario id (FORMAT.md)."),
        _f("scenario_type", pa.string(), "Scenario type, e.g. one of the 14 synthetic types."),
    ]


def _first_collision() -> list[pa.Field]:
    """What the drive hit first at fault (sim.metrics.first_at_fault_collision)."""
    return [
        _f("at_fault_collision_step", pa.int32(), "Step (0.1 s from the scenario start) of the drive's first "
           "at-fault collision; NULL if none (and in files written before these columns).", True),
        _f("at_fault_collision_type", pa.string(), "Its collision class: stopped_track | active_front | active_lateral "
           "(METRICS.md; sim.collisions.CollisionType); NULL if none.", True),
        _f("at_fault_collision_object", pa.string(), "Category of the object hit (FORMAT.md: vehicle, pedestrian, "
           "bicycle, traffic_cone, barrier, czone_sign, generic_object); NULL if none.", True),
    ]


def _ego(prefix: str = "ego") -> list[pa.Field]:
    return [
        _f(f"{prefix}_x_m", pa.float64(), f"{prefix} rear-axle x in the map frame [m]."),
        _f(f"{prefix}_y_m", pa.float64(), f"{prefix} rear-axle y in the map frame [m]."),
        _f(f"{prefix}_heading_rad", pa.float64(), f"{prefix} heading in the map frame [rad]."),
        _f(f"{prefix}_speed_mps", pa.float64(), f"{prefix} speed [m/s]."),
    ]


def _reasons() -> list[pa.Field]:
    return [
        _f("reasons", pa.list_(pa.string()),
           "Event types whose credit window covers this step: subset of failure/risk/conflict (METHOD.md §4)."),
        _f("primary_reason", pa.string(), "Highest of the reasons by failure > risk > conflict (the memory bucket key)."),
        _f("min_ttc_s", pa.float64(), "Minimum time to collision at this step [s]; NULL when nothing is on course.", True),
    ]


def _targets() -> list[pa.Field]:
    return [
        _f("target_ids", pa.list_(pa.int32()), "Anchor ids of the stored positives, best first (<= 256, METHOD.md §5.6)."),
        _f("target_scores", pa.list_(pa.float32()),
           "Retrieved scores y_i of target_ids, same order; also DER's stored response u_x (METHOD.md §6)."),
        _f("best_score", pa.float64(), "y* = max target score; NULL when no anchor was valid.", True),
    ]


def _sample_ref() -> list[pa.Field]:
    return [
        _f("sample_id", pa.string(), "Stable sample id '<run>/<round>/<scenario_id>/<step>' of the mined state."),
        _f("sample_path", pa.string(),
           "The .npz holding the sample's SceneFeatures, relative to the store root (model.samples).", True),
        _f("sample_index", pa.int32(), "Row of the sample inside sample_path.", True),
    ]


METRICS = _schema("metrics", "One row per scenario of one closed-loop evaluation (shard = '<split>.<protocol>').", [
    *_ids(),
    _f("score", pa.float64(), "Per-scenario benchmark score in [0, 1] (METRICS.md)."),
    *(_f(name, pa.float64(), f"Per-scenario metric {name} in [0, 1] (METRICS.md).") for name in METRIC_NAMES),
    *_first_collision(),
])

SCORES = _schema("scores", "One row per evaluated (split, protocol, planner): the benchmark summary.", [
    _f("split", pa.string(), "Scenario set evaluated, e.g. synth-val, synth-hard."),
    _f("protocol", pa.string(), "NR (non-reactive, log agents) or R (reactive, IDM agents)."),
    _f("planner", pa.string(), "Planner name: 'checkpoint:<path relative to the store>' for the round's policy."),
    _f("role", pa.string(), "policy (the round's policy pi_r, a checkpoint) | reference (a named planner beside "
       "it: the log-replay expert, idm, pdm, ...). Older files lack it: NULL.", True),
    _f("num_scenarios", pa.int64(), "Scenarios evaluated."),
    _f("score", pa.float64(), "Benchmark score = mean per-scenario score x 100."),
    *(_f(f"mean_{name}", pa.float64(), f"Mean of {name} over the scenarios.") for name in METRIC_NAMES),
])

ROLLOUT_STEPS = _schema("rollout_steps", "One row per scenario per simulated step of pi_r's NR rollout (METHOD.md §4).", [
    *_ids(),
    _f("step", pa.int32(), "Simulation step index (0.1 s steps from the scenario start)."),
    _f("time_s", pa.float64(), "Time since the scenario start [s]."),
    *_ego("ego"),
    _f("ego_state", pa.list_(pa.float64()),
       "The ego's full rear-axle state (7: x, y, heading, speed, accel, steering, steering rate; sim.controller.StateIndex)."),
    *_ego("expert"),
    _f("expert_valid", pa.bool_(), "The logged ego exists at this step (expert_* are NaN otherwise)."),
    _f("progress_m", pa.float64(), "Ego progress along the expert route since the start [m]."),
    _f("expert_progress_m", pa.float64(), "Expert (log) progress along the same route [m]."),
    _f("min_ttc_s", pa.float64(), "Minimum time to collision at this step [s]; NULL when nothing is on course.", True),
    _f("at_fault_collision", pa.bool_(), "An at-fault collision happens at this step."),
    _f("off_road", pa.bool_(), "A corner is more than the off-road limit outside the drivable area."),
    _f("off_road_m", pa.float64(), "Worst ego corner's distance outside the drivable area [m] (<= 0 inside)."),
    _f("failure", pa.bool_(), "Failure event at this step: at-fault collision or off-road (METHOD.md §4)."),
    _f("risk", pa.bool_(), "Risk event: min TTC below the risk bound (METHOD.md §4)."),
    _f("conflict", pa.bool_(), "Conflict event: decision inconsistent with the expert (METHOD.md §4)."),
    _f("ego_lane_id", pa.string(), "Lane the ego is assigned to (sim.metrics ego_lane); NULL off every lane.", True),
    _f("in_multiple_lanes", pa.bool_(), "The ego box is not within one lane (or linked lanes)."),
    _f("in_intersection", pa.bool_(), "The ego is inside an intersection area."),
    _f("anchor_index", pa.int32(), "Executed (argmax) anchor id; NULL for non-anchor planners.", True),
    _f("anchor_probability", pa.float32(), "pi(a | s) of the executed anchor.", True),
    _f("top_index", pa.list_(pa.int32()), f"The policy's top {TOP_ANCHORS} anchor ids, best first.", True),
    _f("top_logits", pa.list_(pa.float32()), "Logits z of top_index, same order.", True),
])

ROLLOUT_EVENTS = _schema("rollout_events", "One row per scenario of pi_r's NR rollout: its first failure and the "
                         "round's NR evaluation of pi_r (full-length drive; METHOD.md §4).", [
    *_ids(),
    _f("batch_index", pa.int32(), "Lockstep batch of the shard the scenario was simulated in (tasks.rollout)."),
    _f("batch_row", pa.int32(), "Row of the scenario inside that batch."),
    _f("protocol", pa.string(), "NR (non-reactive, log agents)."),
    _f("planner", pa.string(), "Planner name, 'checkpoint:<path relative to the store>' for pi_r."),
    _f("num_steps", pa.int32(), "Rows in rollout_steps: simulated steps up to and including t_F."),
    _f("failure_step", pa.int32(), "t_F, the first failure step; NULL if the rollout never failed.", True),
    _f("failure_kind", pa.string(), "collision (at fault) | off_road; NULL if the rollout never failed.", True),
    _f("num_risk_steps", pa.int32(), "Mined steps carrying the risk reason."),
    _f("num_mined", pa.int32(), "Mined steps of the scenario (METHOD.md §4 I_r)."),
    _f("score", pa.float64(), "Per-scenario NR benchmark score in [0, 1] of the full drive (METRICS.md)."),
    *(_f(name, pa.float64(), f"Per-scenario metric {name} in [0, 1] of the full drive.") for name in METRIC_NAMES),
    *_first_collision(),
])

MINED_FRAMES = _schema("mined_frames", "One row per mined step t in I_r (METHOD.md §4 credit windows).", [
    *_ids(),
    _f("step", pa.int32(), "Mined step t."),
    *_reasons(),
    _f("failure_step", pa.int32(), "t_F, the rollout's first failure step; NULL if it never failed.", True),
    _f("steps_to_failure", pa.int32(), "t_F - t; NULL if the rollout never failed.", True),
    *_ego("ego"),
])

TARGETS = _schema("targets", "One row per mined frame after retrieval: the R² target D_r (METHOD.md §5).", [
    *_sample_ref(),
    *_ids(),
    _f("step", pa.int32(), "Mined step t."),
    *_reasons(),
    _f("state_class", pa.string(), "Deviation class near | recoverable | far (METHOD.md §5.1)."),
    _f("deviation_position_m", pa.float64(), "Distance from the logged ego at the same time [m]."),
    _f("deviation_heading_rad", pa.float64(), "Absolute heading difference from the log [rad]."),
    _f("deviation_speed_mps", pa.float64(), "Absolute speed difference from the log [m/s]."),
    _f("deviation_progress_m", pa.float64(), "Progress along the route minus the log's [m] (negative: behind)."),
    _f("num_candidates", pa.int32(), "Route-compatible anchors scored (<= 1024, METHOD.md §5.2)."),
    _f("num_valid", pa.int32(), "Candidates with Q > 0 (METHOD.md §5.3)."),
    _f("discarded", pa.bool_(), "True when the frame gives no target (discard_reason): kept here only to be counted."),
    _f("discard_reason", pa.string(), "Why it was discarded: no_valid_anchor | no_expert_future | low_best_score "
       "(y* <= retrieve.min_best_score, the code's frame filter) | class_not_retrieved (its state class is "
       "not in retrieve.classes); NULL if kept.", True),
    _f("mode", pa.string(), "Retrieval mode: r2 (METHOD.md §5) | road (RoaD-style: the log re-anchored)."),
    *_targets(),
    _f("best_q", pa.float64(), "Q of the teacher (the best target anchor); NULL in road mode or when discarded.", True),
    _f("policy_anchor_index", pa.int32(), "The anchor pi_r chose at this state in the rollout.", True),
    _f("failure_step", pa.int32(), "t_F of the rollout; NULL if it never failed.", True),
    _f("steps_to_failure", pa.int32(), "t_F - t; NULL if the rollout never failed.", True),
    *_ego("ego"),
    _f("ego_state", pa.list_(pa.float64()), "The rollout's ego rear-axle state (7, sim.controller.StateIndex)."),
    _f("history_x_m", pa.list_(pa.float64()), "Ego box-centre x over the last 2 s (21 steps, oldest first; NaN: none) [m]."),
    _f("history_y_m", pa.list_(pa.float64()), "Ego box-centre y over the same steps [m]."),
    _f("history_heading_rad", pa.list_(pa.float64()), "Ego heading over the same steps [rad]."),
])

MEMORY = _schema("memory", "One row per sample kept in the replay memory M_{r+1} after round r (METHOD.md §6).", [
    *_sample_ref(),
    _f("source_round", pa.int32(), "Round in which the sample was mined and retrieved."),
    *_ids(),
    _f("step", pa.int32(), "Mined step t of the sample."),
    *_reasons(),
    _f("state_class", pa.string(), "Deviation class near | recoverable | far."),
    *_targets(),
    _f("response_logits", pa.list_(pa.float32()),
       "The policy's logits o_θ(x) at target_ids (same order) when the sample entered the memory: DER's stored "
       "response u_x (METHOD.md §6, lpl.der_target 'logits'); NULL when none was recorded (then no DER term).", True),
    _f("difficulty", pa.float64(),
       "h(x): mean L_AS seen in this round's training; for an old sample not revisited, its stored priority "
       "(METHOD.md §6; tasks.memory.MemoryConfig.carry_over)."),
    _f("revisited", pa.bool_(), "h(x) was measured in this round's training (else carried over)."),
    _f("utility", pa.float64(), "u(x) = reason, class, TTC and score terms (METHOD.md §6)."),
    _f("priority", pa.float64(), "rho = alpha N(h) + beta N(u), min-max N over the pool."),
    _f("bucket", pa.string(), "Selection bucket '<scenario_type>|<state_class>|<primary_reason>'."),
])

SAMPLE_LOSSES = _schema("sample_losses", "One row per sample per training epoch of round r: what h(x) averages.", [
    _f("sample_id", pa.string(), "Sample id (targets/memory sample_id, or the expert sample's id)."),
    _f("source", pa.string(), "new (D_r) | memory (M_r) | expert (D_E^r)."),
    _f("epoch", pa.int32(), "Training epoch of the round, from 0."),
    _f("loss_as", pa.float64(), "L_AS of the sample (METHOD.md §3); the mean over the epoch's visits "
       "(a memory sample may be replayed more than once an epoch)."),
    _f("loss_der", pa.float64(), "L_DER of the sample (mean over the epoch's visits); NULL for non-memory "
       "samples or with DER off.", True),
])

RESPONSES = _schema("responses", "One row per new sample D_r of round r: the trained policy's response at its "
                    "stored anchors, what the memory stores as DER's u_x (METHOD.md §6).", [
    _f("sample_id", pa.string(), "Sample id '<run>/<round>/<scenario_id>/<step>' (targets.sample_id)."),
    _f("target_ids", pa.list_(pa.int32()), "The sample's stored anchor ids (targets.target_ids)."),
    _f("response_logits", pa.list_(pa.float32()), "Logits o_θ(x) of the round's trained policy at target_ids."),
])


def _before_after(name: str, what: str, unit: str = "") -> list[pa.Field]:
    return [_f(f"{name}_{when}", pa.float64(), f"{what} {label}{unit}; NULL without such samples.", True)
            for when, label in (("before", "of pi_{r-1}, before this round's training"),
                                ("after", "of pi_r, after it"))]


TRAIN_DIAGNOSTICS = _schema("train_diagnostics", "One row per round r's training: what shows a collapse coming "
                            "(model.diagnostics; the round_diagnostics view adds the targets' figures).", [
    _f("num_new", pa.int64(), "Retrieved samples of the round (D_r before the hold-out)."),
    _f("num_trained", pa.int64(), "Of them, the samples trained on (not held out)."),
    _f("num_held_out", pa.int64(), "Samples of the held-out scenarios (lpl.holdout_fraction)."),
    _f("held_out_scenarios", pa.int64(), "Scenarios held out of the round's training."),
    _f("q_y_entropy", pa.float64(), "Mean entropy of q^Y over the positives of the trained samples [nats] "
       "(log |P| is uniform).", True),
    _f("median_positives", pa.float64(), "Median positives |P| per trained sample (lpl.positive_margin).", True),
    _f("der_target_entropy", pa.float64(), "Mean entropy of the DER targets softmax(u_x / eps_d) of the memory "
       "replayed this round [nats]; NULL without memory or DER.", True),
    _f("stored_response_entropy", pa.float64(), "The same for the responses the new samples take into the memory "
       "(the next round's DER targets) [nats].", True),
    _f("positive_margin", pa.float64(), "lpl.positive_margin (NULL: every y > 0 is a positive).", True),
    _f("teacher_target", pa.string(), "lpl.teacher_target: soft | argmax."),
    _f("der_target", pa.string(), "lpl.der_target: logits | scores."),
    *_before_after("expert_top1", "Top-1 over all K on expert-state samples (argmax has y*)"),
    *_before_after("expert_pick_distance_m", "Mean distance of the argmax anchor from the expert future", " [m]"),
    *_before_after("train_top1", "Top-1 on the retrieved frames trained on"),
    *_before_after("held_out_top1", "Top-1 on the retrieved frames of the held-out scenarios"),
    *[f for name, where in (("expert", "expert-state samples"), ("train", "the retrieved frames trained on"),
                            ("held_out", "the held-out scenarios' retrieved frames"))
      for f in (*_before_after(f"{name}_pick_in_p", f"Share of {where} whose argmax over all K is a positive "
                               "of L_AS (within lpl.positive_margin of y*)"),
                *_before_after(f"{name}_pick_score", f"Mean y(argmax) / y* on {where} (0: the argmax is not a "
                               "stored candidate)"))],
])

BACKWARD_TRANSFER = _schema(
    "backward_transfer",
    "One row per (split, protocol, source round s) after round r: the round-r policy's score on the scenarios "
    "mined in an earlier round s < r (METHOD.md §6 forgetting; shard = '<split>').", [
        _f("split", pa.string(), "Scenario set evaluated (the rounds' set)."),
        _f("protocol", pa.string(), "NR or R."),
        _f("planner", pa.string(), "The round-r policy, 'checkpoint:<path relative to the store>'."),
        _f("source_round", pa.int32(), "Round s whose rollouts mined these scenarios (s < r)."),
        _f("num_scenarios", pa.int64(), "Distinct scenarios mined in round s."),
        _f("score", pa.float64(), "Round-r policy's benchmark score on them (mean per-scenario score x 100)."),
        _f("score_at_source", pa.float64(),
           "Score on the same scenarios of the policy trained in round s (right after learning them).", True),
        _f("backward_transfer", pa.float64(),
           "score - score_at_source: negative = forgotten since round s, positive = still improving.", True),
    ])

SCHEMAS: dict[str, pa.Schema] = {
    "metrics": METRICS, "scores": SCORES, "rollout_steps": ROLLOUT_STEPS, "rollout_events": ROLLOUT_EVENTS,
    "mined_frames": MINED_FRAMES, "targets": TARGETS, "memory": MEMORY, "sample_losses": SAMPLE_LOSSES,
    "backward_transfer": BACKWARD_TRANSFER, "responses": RESPONSES, "train_diagnostics": TRAIN_DIAGNOSTICS,
}
# The stage folder each table is written under (the views glob every stage folder; this is the convention).
STAGE_OF = {"metrics": "evaluate", "scores": "evaluate", "rollout_steps": "rollout", "rollout_events": "rollout",
            "mined_frames": "mine", "targets": "retrieve", "memory": "memory", "sample_losses": "train",
            "backward_transfer": "evaluate", "responses": "train", "train_diagnostics": "train"}


class SchemaError(ValueError):
    """A table does not fit its registered schema (one line naming table, column and fix)."""


def doc(table: str, column: str) -> str:
    """The documentation of one column (path columns included)."""
    fields = {f.name: f for f in (*PATH_COLUMNS, PATH_COLUMN, *SCHEMAS[table])}
    return fields[column].metadata[DOC_KEY].decode()


def view_schema(table: str) -> pa.Schema:
    """Columns of the catalog view of ``table``: run, round, shard, the file's columns, path."""
    return pa.schema([*PATH_COLUMNS, *SCHEMAS[table], PATH_COLUMN])


def empty(table: str) -> pa.Table:
    return SCHEMAS[table].empty_table()


def placeholder_rows(table: str, n: int) -> pa.Table:
    """n rows of ``table`` filled from the column types (strings, counters, halves, NULL
    otherwise): for benches and storage tests, which only need well-formed files."""

    def column(field: pa.Field) -> list:
        if pa.types.is_string(field.type):
            return [f"{field.name}{i}" for i in range(n)]
        if pa.types.is_integer(field.type):
            return list(range(n))
        if pa.types.is_floating(field.type):
            return [0.5 * i for i in range(n)]
        if pa.types.is_boolean(field.type):
            return [i % 2 == 0 for i in range(n)]
        return [None] * n

    return pa.table({f.name: pa.array(column(f), f.type) for f in SCHEMAS[table]}, schema=SCHEMAS[table])


def conform(table: str, data: pa.Table) -> pa.Table:
    """``data`` with the columns of ``table`` in schema order and cast to the schema's types.

    Extra columns are an error rather than silently dropped: they mean writer and schema
    disagree. Raises SchemaError naming the table and the column.
    """
    schema = SCHEMAS[table]
    missing = [n for n in schema.names if n not in data.column_names]
    extra = [n for n in data.column_names if n not in schema.names]
    if missing or extra:
        raise SchemaError(f"table {table}: missing columns {missing}, unexpected columns {extra}; "
                          f"write exactly the columns of r2lpl.storage.schemas.SCHEMAS[{table!r}]")
    columns = []
    for field in schema:
        col = data.column(field.name)
        if not field.nullable and col.null_count:
            raise SchemaError(f"table {table}: column {field.name} has {col.null_count} nulls but is not nullable")
        try:
            columns.append(col.cast(field.type))
        except (pa.ArrowInvalid, pa.ArrowNotImplementedError) as e:
            raise SchemaError(f"table {table}: column {field.name} ({col.type}) cannot be cast to {field.type}: {e}") from e
    return pa.Table.from_arrays(columns, schema=schema)


def nullable(values: np.ndarray, null: np.ndarray, type_: pa.DataType) -> pa.Array:
    """An Arrow column of ``values`` (N,) with nulls where ``null`` (N,)."""
    return pa.array(np.where(null, 0, values), type=type_, mask=np.asarray(null, bool))

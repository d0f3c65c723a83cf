"""Views over the catalog's Parquet views, SQL only (made by `catalog.Catalog` in every session
whose views include all the ones a derived view reads; a query naming it gets them).

``round_diagnostics`` (issue 19): per run and round, what shows a round collapsing before its
scores do — teacher concentration of the kept targets (the most frequent teacher's share and
the ten most frequent's), frames per class, primary reason and discard reason, joined with the
train stage's ``train_diagnostics`` row (entropy of q^Y and of the DER targets, top-1 and pick
distance before and after training, held-out top-1).
"""

from __future__ import annotations

from typing import Iterable

from r2lpl.storage import schemas

_COUNTS = ", ".join(
    [f"count(*) FILTER (NOT discarded AND state_class = '{c}') AS kept_{c}" for c in schemas.STATE_CLASSES]
    + [f"count(*) FILTER (NOT discarded AND primary_reason = '{g}') AS kept_{g}" for g in schemas.REASONS]
    + [f"count(*) FILTER (discarded AND discard_reason = '{r}') AS discarded_{r}"
       for r in schemas.DISCARD_REASONS])
ROUND_DIAGNOSTICS_SQL = f"""
WITH kept AS (SELECT run, round, target_ids[1] AS teacher FROM targets WHERE NOT discarded AND len(target_ids) > 0),
     per_teacher AS (SELECT run, round, teacher, count(*) AS n FROM kept GROUP BY ALL),
     ranked AS (SELECT *, row_number() OVER (PARTITION BY run, round ORDER BY n DESC, teacher) AS rank
                FROM per_teacher),
     concentration AS (SELECT run, round, CAST(sum(n) AS BIGINT) AS kept_targets, count(*) AS distinct_teachers,
                              CAST(max(n) / sum(n) AS DOUBLE) AS teacher_top1_share,
                              CAST(sum(n) FILTER (rank <= 10) / sum(n) AS DOUBLE) AS teacher_top10_share
                       FROM ranked GROUP BY ALL),
     counts AS (SELECT run, round, count(*) AS mined_frames, {_COUNTS} FROM targets GROUP BY ALL)
SELECT coalesce(c.run, d.run) AS run, coalesce(c.round, d.round) AS round, c.mined_frames,
       coalesce(k.kept_targets, 0) AS kept_targets, k.distinct_teachers, k.teacher_top1_share,
       k.teacher_top10_share, c.* EXCLUDE (run, round, mined_frames), d.* EXCLUDE (run, round, shard, path)
FROM counts c LEFT JOIN concentration k ON k.run = c.run AND k.round = c.round
FULL JOIN train_diagnostics d ON d.run = c.run AND d.round = c.round
"""
DERIVED_VIEWS: dict[str, tuple[str, tuple[str, ...]]] = {
    # per round: teacher concentration (top-1 / top-10 share of the kept targets' teachers),
    # frames per class, reason and discard reason, and the train stage's diagnostics
    "round_diagnostics": (ROUND_DIAGNOSTICS_SQL, ("targets", "train_diagnostics")),
}


def reads_of(names: Iterable[str]) -> set[str]:
    """``names`` plus every view the derived views among them read."""
    names = set(names)
    return names | {t for d, (_, reads) in DERIVED_VIEWS.items() if d in names for t in reads}

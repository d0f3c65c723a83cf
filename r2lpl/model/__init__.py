"""r2lpl.model: the anchor planner (METHOD.md §1–3).

Public modules: ``anchors`` (the anchor library), ``features`` (scene features from a sim
Observation), ``planner`` (AnchorPlanner and its presets), ``checkpoint`` (save / load),
``policy`` (the ``checkpoint:PATH`` sim planner); training modules: ``losses``, ``targets``,
``samples``, ``train``.
"""

__all__ = ["anchors", "features", "planner", "checkpoint", "policy",
           "losses", "targets", "samples", "train"]

"""r2lpl.storage: the artifact store, its DuckDB catalog, table schemas and resume.

Depends on nothing else of ours (stdlib, pyarrow, duckdb only).

- ``schemas``: ``SCHEMAS`` (Arrow schema per table), ``view_schema``, ``conform``, ``doc``.
- ``store``: ``Store`` (atomic ``write_parquet`` / ``write_bytes`` / ``write_with``, ``sha256``,
  ``abspath``, ``artifact_path``), ``ArtifactFile``.
- ``catalog``: ``Catalog`` (``register_run``, ``register_artifact``, ``stage_started``,
  ``stage_finished``, ``find_artifacts``, ``query``, ``connect``), ``CatalogError``.
- ``resume``: ``stage_key``, ``code_version``, ``cached``, ``check``.
- ``drive_log`` (``DriveLog``, ``Boxes``, ``MapLayers``) and ``mcap_log`` (``write_drive``, ``read_drive``):
  one drive as arrays and as an MCAP file (imported where used: they bring protobuf).
- ``views``: ``DERIVED_VIEWS`` (SQL views over the Parquet views: ``round_diagnostics``).
"""

from r2lpl.storage import catalog, resume, schemas, store, views

__all__ = ["catalog", "resume", "schemas", "store", "views"]

"""r2lpl.storage: the artifact store, its DuckDB catalog, table schemas and resume.

Depends on nothing else of ours (stdlib, pyarrow, duckdb only).

- ``schemas``: ``SCHEMAS`` (Arrow schema per table), ``view_schema``, ``conform``, ``doc``.
- ``store``: ``Store`` (atomic ``write_parquet`` / ``write_bytes`` / ``write_with``, ``sha256``,
  ``abspath``, ``artifact_path``), ``ArtifactFile``.
- ``catalog``: ``Catalog`` (``register_run``, ``register_artifact``, ``stage_started``,
  ``stage_finished``, ``find_artifacts``, ``query``, ``connect``), ``CatalogError``; it stands
  on ``catalog_file`` (the DuckDB instance, attach with retry on lock, the readers' snapshot),
  ``processes`` (is an attempt's process alive) and ``sql`` (the tables a query reads;
  ``to_json`` / ``to_csv`` for `r2lpl sql`).
- ``resume``: ``stage_key``, ``code_version``, ``cached``, ``check``.
- ``drive_log`` (``DriveLog``, ``Boxes``, ``MapLayers``) and ``mcap_log`` (``write_drive``, ``read_drive``):
  one drive as arrays and as an MCAP file (imported where used: they bring protobuf).
- ``views``: the session views over the Parquet tables (``view_sql``, ``damage``,
  ``create_views``) and ``DERIVED_VIEWS`` (SQL views over those: ``round_diagnostics``,
  ``pick_consistency``).
"""

from r2lpl.storage import catalog, catalog_file, processes, resume, schemas, sql, store, views

__all__ = ["catalog", "catalog_file", "processes", "resume", "schemas", "sql", "store", "views"]

"""The LeRobot importer: a local LeRobot v3.0 dataset folder into an imported store.

Cut by concern: `layout` (the v3 layout's paths and names, shared with the exporter),
`reading` (info.json, the parquet files and the videos, each checked and named when it is not
what the layout says), `importer` (the import).
"""

from pipeline.sources.lerobot.importer import LerobotImportReport, import_lerobot

__all__ = ["LerobotImportReport", "import_lerobot"]

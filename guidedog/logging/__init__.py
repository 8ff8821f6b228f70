"""Loggers (CSV, TensorBoard, wandb offline), per-episode records and the JSON sanitiser: the run's written output,
one reader and one writer for each file.

Layer: imports no other guidedog package (so never training, algorithms or analysis)."""

from guidedog.logging.jsonable import to_jsonable
from guidedog.logging.loggers import LOGGER_KINDS, log_metrics, make_logger
from guidedog.logging.records import (
    COLUMN_TYPES,
    COLUMNS,
    EpisodeRecorder,
    RecordsError,
    as_columns,
    read_columns,
    read_records,
    spl,
)

__all__ = ["COLUMNS", "COLUMN_TYPES", "LOGGER_KINDS", "EpisodeRecorder", "RecordsError", "as_columns", "log_metrics",
           "make_logger", "read_columns", "read_records", "spl", "to_jsonable"]

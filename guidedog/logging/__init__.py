"""Loggers (CSV, TensorBoard, wandb offline) and per-episode records: the run's written output, one reader and
one writer for each file."""

from guidedog.logging.loggers import LOGGER_KINDS, log_metrics, make_logger
from guidedog.logging.records import COLUMNS, EpisodeRecorder, RecordsError, as_columns, read_records, spl

__all__ = ["COLUMNS", "LOGGER_KINDS", "EpisodeRecorder", "RecordsError", "as_columns", "log_metrics", "make_logger",
           "read_records", "spl"]

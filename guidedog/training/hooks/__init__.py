"""The hooks every run uses, one concept per file; users add their own :class:`Hook` subclasses beside them."""

from guidedog.training.hooks.checkpoint import CheckpointHook
from guidedog.training.hooks.curriculum import RESET_PROBABILITY, CurriculumHook, ResetProbability
from guidedog.training.hooks.end_on import EndOnHook, EndOnSwitch
from guidedog.training.hooks.evaluation import EvaluationHook
from guidedog.training.hooks.logger import LoggerHook
from guidedog.training.hooks.progress import ProgressHook
from guidedog.training.hooks.records import RecordsHook
from guidedog.training.hooks.scheduled_input import ScheduledInput, ScheduleHook
from guidedog.training.hooks.summary import SummaryHook, format_summary
from guidedog.training.hooks.weight_average import WeightAverageHook
from guidedog.training.trainer import Hook

__all__ = ["RESET_PROBABILITY", "CheckpointHook", "CurriculumHook", "EndOnHook", "EndOnSwitch", "EvaluationHook",
           "Hook", "LoggerHook", "ProgressHook", "RecordsHook", "ResetProbability", "ScheduleHook",
           "ScheduledInput", "SummaryHook", "WeightAverageHook", "format_summary"]

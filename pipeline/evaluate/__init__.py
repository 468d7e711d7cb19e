"""Evaluation core: trajectory-level aggregation, av2 metrics, paired bootstrap, the report.

The figure and submission modules (matplotlib, pandas) are imported on their own:
``pipeline.evaluate.figures`` and ``pipeline.evaluate.submission``.
"""

from pipeline.evaluate.errors import EvaluationError
from pipeline.evaluate.report import DatasetInfo, Evaluation, build_report, evaluate, write_report

__all__ = ["DatasetInfo", "Evaluation", "EvaluationError", "build_report", "evaluate",
           "write_report"]

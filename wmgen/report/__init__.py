"""The safety-inspection report (``wmgen report``): one self-contained HTML page plus
``report.json`` describing what a checkpoint's planner believes and where it is unsure.

``build_report(ReportConfig)`` is the library entry point; docs/report.md explains the
sections and thresholds.
"""

from wmgen.report.builder import ReportConfig, build_report, json_path

__all__ = ["ReportConfig", "build_report", "json_path"]

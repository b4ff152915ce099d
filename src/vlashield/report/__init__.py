"""The report: ``summary.json`` (schema'd figures of a run), ``report.html`` (self-contained page) and the
paired videos. Built from a demo folder's stored artifacts alone (``vla-shield report DIR``)."""

from vlashield.report.html import build_report
from vlashield.report.summary import build_summary, validate_summary, write_summary

__all__ = ["build_report", "build_summary", "validate_summary", "write_summary"]

"""Analysis of recordings: evaluation, calibration, reports and CSV export."""

"""Analysis of recordings: evaluation, calibration, reports, and CSV and ROS 2 export."""

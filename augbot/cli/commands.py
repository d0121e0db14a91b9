"""Every ``augbot`` command in one table: its help line, its description, its arguments and its
handler, in the order ``augbot --help`` lists them. Each command (or group) is a module of its
own."""

from __future__ import annotations

import argparse
from collections.abc import Callable
from typing import NamedTuple

from augbot.cli import bench, calibration, importing, recordings, runs, scoring, study


class Command(NamedTuple):
    """One subcommand: its help line, its description, its arguments, what it does."""

    help: str
    description: str
    arguments: Callable[[argparse.ArgumentParser], None]
    handler: Callable[[argparse.Namespace], int]


#: Every subcommand, in the order ``augbot --help`` lists them.
COMMANDS: dict[str, Command] = {
    "run": Command(
        "run live: on the robot, or in the simulator",
        "Run sources, estimators and sinks until the data ends or SIGINT/SIGTERM.",
        runs.run_arguments,
        runs.run_command,
    ),
    "replay": Command(
        "feed a recording's sensor data through the estimators again",
        "Replay /uwb, /imu, /sync_point (and /ground_truth) from a recording; every "
        "estimate is recomputed, so a different --config tries different estimator settings on "
        "exactly the same data.",
        runs.replay_arguments,
        runs.replay_command,
    ),
    "eval": Command(
        "error statistics of every estimator in a recording",
        "Score each /estimate/* topic against /ground_truth interpolated at each "
        "estimate's stamp, or, in a recording without ground truth (the real robot), against the "
        "surveyed control points at each /sync_point, per lap and overall: n, RMSE, mean, 95th "
        "percentile and maximum planar error, beside the Cramér-Rao bound.",
        scoring.eval_arguments,
        scoring.eval_command,
    ),
    "info": Command(
        "what a recording holds: topics, rates, tags, gaps, cut short or not, its config",
        "Topics with counts and rates, the tags, the duration, gaps in each tag's UWB stream, "
        "whether the file was cut short or had unreadable chunks, and the stored config's "
        "summary (where the data came from, anchors, estimators).",
        recordings.info_arguments,
        recordings.info_command,
    ),
    "recover": Command(
        "a cut recording (SIGKILL, power loss) rewritten with its summary and index",
        "Read every record a cut recording still holds and write them, unchanged, to a new file "
        "finished with its summary and index, which the mcap package and Foxglove need.",
        recordings.recover_arguments,
        recordings.recover_command,
    ),
    "calibrate": Command(
        "measure anchor range biases and the IMU heading offset from a recording",
        "From a recording with a reference (ground truth, or control points), "
        "measure each anchor's range bias and the IMU heading offset, print them, and write a "
        "config fragment: replay or run with --config SCENARIO --config FRAGMENT to use them.",
        calibration.calibrate_arguments,
        calibration.calibrate_command,
    ),
    "survey": Command(
        "estimate the anchors' positions from a recording of tags moving about",
        "Solve the anchors' x, y (heights given) jointly with every tag's path, from all the "
        "ranges of a recording (a lap, a walk), NLoS-robust; the frame fixed by three anchors or "
        "by the control points passed. Prints each anchor with its standard deviation and range "
        "residuals, names anchors poorly determined or inconsistent, and writes a config "
        "fragment.",
        calibration.survey_arguments,
        calibration.survey_command,
    ),
    "export": Command(
        "write each topic of a recording as a CSV file",
        "One CSV per topic, flat columns (nested fields joined with '.', ranges one "
        "row each), units in the headers.",
        recordings.export_arguments,
        recordings.export_command,
    ),
    "report": Command(
        "figures and a summary of a recording (PNG, SVG and Markdown)",
        "One trajectory panel per estimator over the room, the error over time (rolling "
        "median), the error CDF, the error at each control point across laps, and a Markdown "
        "summary with the evaluation table.",
        scoring.report_arguments,
        scoring.report_command,
    ),
    "compare": Command(
        "the same estimators on several recordings, side by side",
        "One table (RMSE, median, p95, max, n, refused) of every estimator on every recording "
        "(several runs, seeds, or replays of one recording with other settings), and with --out "
        "one error CDF figure of them all.",
        scoring.compare_arguments,
        scoring.compare_command,
    ),
    "study": Command(
        "recordings x settings x seeds in one command: cached, ranked and drawn",
        "Run every case of STUDY.toml (each recording, import or simulated seed under each "
        "variant and grid point: a replay or simulation, then eval) on every core or on a Dask "
        "cluster (--cluster), each result cached by content, and write one table (Markdown, "
        "CSV, JSON), a leaderboard across cases and the figures to --out.",
        study.study_arguments,
        study.study_command,
    ),
    "import-bag": Command(
        "convert a ROS 1 or ROS 2 bag (AugBot's, LinkTrack's, an IMU, motion capture)",
        "Convert a ROS 1 bag or a ROS 2 bag (sqlite3 or MCAP storage) into a recording that "
        "replays and evaluates like a native one: the original AugBot's topics (Augbot/tagFull, "
        "synchPoint, position), Nooploop LinkTrack ranges (nlink_parser LinktrackTagframe0, "
        "Nodeframe2/3, anchors from Nodeframe1), sensor_msgs/Imu, and ground truth from a pose, "
        "transform, odometry or /tf topic; --map names what the types do not say. Every topic "
        "not used is listed; a bag that gives no UWB frame is exit 2.",
        importing.import_bag_arguments,
        importing.import_bag_command,
    ),
    "import-rosbag": Command(
        "import-bag's old name (the same command)",
        "The same as import-bag, kept for scripts written for the original AugBot's bags.",
        importing.import_bag_arguments,
        importing.import_bag_command,
    ),
    "import-csv": Command(
        "convert a tabular UWB log (CSV) and its ground truth to an augbot recording",
        "Read the range log, anchors and ground truth that SPEC.toml describes (wide or long "
        "layout, time formats and offsets, lever arms, frame transform; see "
        "configs/import/lias_planar.toml) into a recording that replays and evaluates like a "
        "native one, one tag_id per tag.",
        importing.import_csv_arguments,
        importing.import_csv_command,
    ),
    "import-uart": Command(
        "convert a terminal capture of a DWM1001's UART (lec, les, lep, listener) to a recording",
        "Run the live DWM1001 parser over a text capture (screen, minicom -C, grabserial -t, ts): "
        "every valid range kept, prompts, echoes and log lines skipped, corrupt lines rejected and "
        "counted, as a live run counts them; a listener's lines give one tag each.",
        importing.import_uart_arguments,
        importing.import_uart_command,
    ),
    "bench": Command(
        "measure performance figures, each beside its baseline",
        "Measure augbot's performance figures in this process, each next to the "
        "baseline it is compared with, measured in the same run.",
        bench.bench_arguments,
        bench.bench_command,
    ),
}

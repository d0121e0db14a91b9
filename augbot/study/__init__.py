"""Studies: recordings × settings × seeds, each case a replay (or a simulation) followed by
``eval``, cached by content, run on a local process pool or a Dask cluster, and written as one
table, a leaderboard and figures (``augbot study``; docs/guide/studies.md)."""

from augbot.study.engines import DaskEngine, Done, Engine, LocalEngine
from augbot.study.results import leaderboard, rows, write_outputs
from augbot.study.runner import Cache, Outcome, StudyRun, prepare, run_study
from augbot.study.spec import Study, StudyFile, cases, load_study

__all__ = [
    "Cache",
    "DaskEngine",
    "Done",
    "Engine",
    "LocalEngine",
    "Outcome",
    "Study",
    "StudyFile",
    "StudyRun",
    "cases",
    "leaderboard",
    "load_study",
    "prepare",
    "rows",
    "run_study",
    "write_outputs",
]

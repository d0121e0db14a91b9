"""One case, made ready and run: its effective config and content key (here), and its replay or
simulation followed by ``eval`` (on whichever machine runs it).

A case's key is the SHA-256 of what decides its result: the input recording's bytes (a
simulation's seed and duration instead), the effective config (the recording's own, under the
variant's files and ``--set``), what is scored, and augbot's version with a fingerprint of its
source (so a code change is a new key, not a stale result). :func:`run_case` needs nothing of the
machine that made the task: the config travels as data, and the recording as its path (a shared
filesystem) or as bytes.
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import hashlib
import json
import logging
import math
import os
import shutil
import signal
import socket
import sys
import tempfile
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from types import FrameType
from typing import Any, Literal

import numpy as np

import augbot
from augbot.analysis.evaluation import error_series, evaluate_data, load, select
from augbot.config import load_config
from augbot.core.parts import Options
from augbot.errors import AugbotError, RecordingError
from augbot.runtime.assembly import run
from augbot.runtime.batch import (
    ReplayJob,
    at_work,
    interruptible,
    replay_config,
    require_replayable,
    run_stopping_on_ctrl_c,
)

#: The points of each estimator's error CDF a case keeps (quantiles 0, 0.5 %, ..., 100 %).
CDF_POINTS = 201


@functools.cache
def fingerprint() -> str:
    """augbot's version and a hash of its source files: ``0.1.0+3f2a9c1d04e7``."""
    root = Path(augbot.__file__).parent
    digest = hashlib.sha256()
    for path in sorted(root.rglob("*.py")):
        digest.update(path.relative_to(root).as_posix().encode())
        digest.update(path.read_bytes())
    return f"{augbot.__version__}+{digest.hexdigest()[:12]}"


def file_sha256(path: Path) -> str:
    digest = hashlib.sha256()
    with path.open("rb") as stream:
        for block in iter(functools.partial(stream.read, 1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


@dataclass(frozen=True, slots=True)
class ScoreSpec:
    """What ``eval`` scores: the estimators kept (all when empty), the window and the tag."""

    estimators: tuple[str, ...] = ()
    start_s: float | None = None
    end_s: float | None = None
    tag: str | None = None


@dataclass(frozen=True, slots=True)
class CaseTask:
    """Everything a worker needs for one case, and its key."""

    key: str
    label: str
    kind: Literal["recording", "sim"]
    #: The effective config, as JSON data (MQTT and the live view off).
    config: dict[str, Any]
    score: ScoreSpec
    #: The recording replayed (a path the worker can read, unless its bytes are sent).
    recording: Path | None = None
    #: Its SHA-256, as the key has it: a worker that reads other bytes refuses the case.
    recording_sha256: str = ""
    seed: int = 0
    duration_s: float | None = None
    #: The augbot the key was made with (:func:`fingerprint`); a worker running another refuses.
    augbot: str = dataclasses.field(default_factory=fingerprint)


def effective_config(
    kind: Literal["recording", "sim"],
    *,
    recording: Path | None = None,
    configs: tuple[Path, ...] = (),
    overrides: tuple[str, ...] = (),
) -> dict[str, Any]:
    """The config a case runs with, as data: a recording's own with ``configs`` and
    ``overrides`` over it (as ``augbot replay`` lays them), or a scenario's (as ``augbot run``
    reads it). A case publishes nowhere and serves no live view."""
    if kind == "recording":
        if recording is None:
            raise ValueError("a recording case needs its recording")
        require_replayable(recording)
        config = replay_config(ReplayJob(recording, None, configs, overrides))
    else:
        config = load_config(list(configs), overrides)
    data = config.model_dump(mode="json")
    data["mqtt"]["url"] = ""
    data["viz"]["enabled"] = False
    return data


def case_key(
    kind: str,
    config: dict[str, Any],
    score: ScoreSpec,
    *,
    recording_sha256: str = "",
    seed: int = 0,
    duration_s: float | None = None,
) -> str:
    """The SHA-256 of everything that decides a case's result."""
    material = {
        "kind": kind,
        "recording": recording_sha256,
        "seed": seed if kind == "sim" else None,
        "duration_s": duration_s if kind == "sim" else None,
        "config": config,
        "score": dataclasses.asdict(score),
        "augbot": fingerprint(),
    }
    return hashlib.sha256(json.dumps(material, sort_keys=True).encode()).hexdigest()


@contextlib.contextmanager
def _quiet(label: str) -> Iterator[None]:
    """A case logs what goes wrong, not each run's closing lines (the study says those), each
    line naming the case (a worker's own logging, if any, is left as it is)."""
    logger = logging.getLogger("augbot")
    level = logger.level
    logger.setLevel(max(logger.getEffectiveLevel(), logging.WARNING))
    handler = logging.StreamHandler(sys.stderr)
    handler.setFormatter(logging.Formatter(f"%(levelname)s %(name)s [case {label}]: %(message)s"))
    logger.addHandler(handler)
    try:
        yield
    finally:
        logger.removeHandler(handler)
        logger.setLevel(level)


log = logging.getLogger(__name__)

#: A case's scratch folder: ``augbot-case-<pid>-…`` in the temporary directory.
CASE_FOLDER = "augbot-case-"


@contextlib.contextmanager
def _case_folder() -> Iterator[str]:
    """A scratch folder for one case, removed afterwards, also when the process is stopped
    mid-case by SIGTERM (systemd, a user's kill: the process then dies of the signal, as
    before, so that its pool sees a dead worker). A process killed outright (SIGKILL, out of
    memory) cannot clean up: its folders are removed by the next case on the same machine,
    once no process has its pid (:func:`sweep_case_folders`)."""
    sweep_case_folders()
    made: list[str] = []

    def stopped(signum: int, frame: FrameType | None) -> None:
        for folder in made:
            shutil.rmtree(folder, ignore_errors=True)
        signal.signal(signum, signal.SIG_DFL)
        os.kill(os.getpid(), signum)

    # a Dask worker runs cases in threads, which cannot take signals: no handler there
    handles = threading.current_thread() is threading.main_thread()
    previous = signal.signal(signal.SIGTERM, stopped) if handles else None
    try:  # the handler covers the folder from its making to its removal
        with tempfile.TemporaryDirectory(prefix=f"{CASE_FOLDER}{os.getpid()}-") as folder:
            made.append(folder)
            yield folder
    finally:
        if handles:
            signal.signal(signal.SIGTERM, previous)


def sweep_case_folders() -> list[Path]:
    """Remove the case folders in the temporary directory whose process is gone (killed
    outright, mid-case); the folders removed."""
    removed = []
    for folder in Path(tempfile.gettempdir()).glob(f"{CASE_FOLDER}*-*"):
        pid = folder.name[len(CASE_FOLDER) :].split("-", 1)[0]
        if not pid.isdigit() or int(pid) == os.getpid() or _alive(int(pid)):
            continue
        shutil.rmtree(folder, ignore_errors=True)
        removed.append(folder)
    if removed:
        log.info("removed %d case folders left by stopped workers in %s", len(removed),
                 tempfile.gettempdir())  # fmt: skip
    return removed


def _alive(pid: int) -> bool:
    """Whether a process with ``pid`` runs (another user's counts)."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


#: What a case's own recording leaves out (it changes no score: the key does not hold it).
SCRATCH_RECORDING = ("record.foxglove=false",)


@at_work()  # in a pool's worker: its clean-up too, before an orphan ends
def run_case(task: CaseTask, recording_bytes: bytes | None = None) -> dict[str, Any]:
    """Run ``task`` here and score it: ``{"eval": <eval --json, its estimators>, "cdf":
    {estimator: quantiles}, "seconds", "host"}``. An :class:`AugbotError` says why it could not."""
    start = time.perf_counter()
    if task.augbot != fingerprint():
        raise AugbotError(
            f"{socket.gethostname()} runs augbot {fingerprint()}, the study "
            f"{task.augbot}: install the same augbot there and restart its "
            "workers (a result of other code would be cached as this one's)"
        )
    # the case's recording is scratch, read once for its score: no Foxglove scene (a quarter
    # of a simulation's time), which no one would open
    config = load_config(
        overrides=SCRATCH_RECORDING, base=task.config, base_origin=f"case {task.label}'s config"
    )
    with _case_folder() as folder, _quiet(task.label):
        out = Path(folder) / "case.mcap"
        if task.kind == "sim":
            options = Options(
                mode="sim",
                record=out,
                duration_s=task.duration_s,
                speed=math.inf,
                seed=task.seed,
                progress=False,
                stop_on_signals=False,
            )
        else:
            source = task.recording
            if recording_bytes is not None:
                source = Path(folder) / "input.mcap"
                source.write_bytes(recording_bytes)
            if source is None or not source.is_file():
                raise RecordingError(
                    f"{source}: no such recording on {socket.gethostname()} "
                    "(no shared filesystem? send the recordings as bytes)"
                )
            _check_recording(task, source)
            options = Options(
                mode="replay",
                record=out,
                speed=math.inf,
                replay=source,
                progress=False,
                stop_on_signals=False,
            )
        with interruptible():  # in a pool's worker: Ctrl-C stops this, and nothing else
            code = run_stopping_on_ctrl_c(lambda: run(config, options))
        if code != 0:
            raise AugbotError(
                f"the {'simulation' if task.kind == 'sim' else 'replay'} "
                f"ended with exit code {code}"
            )
        scored = score(out, task.score)
    return {
        **scored,
        "seconds": time.perf_counter() - start,
        "host": f"{socket.gethostname()}:{os.getpid()}",
    }


def _check_recording(task: CaseTask, source: Path) -> None:
    """Refuse a recording whose bytes are not those the case's key was made from (a cluster
    machine's own, stale copy at the same path; a file replaced while the study runs): its
    result would be cached, and tabled, as that recording's."""
    if task.recording_sha256 and (found := file_sha256(source)) != task.recording_sha256:
        raise RecordingError(
            f"{task.recording} on {socket.gethostname()} is not the study's recording (its "
            f"sha256 {found[:12]}, the study's {task.recording_sha256[:12]}): a stale copy, "
            "or changed since the study began? --send-recordings sends the study's own bytes"
        )


def score(path: Path, spec: ScoreSpec) -> dict[str, Any]:
    """``eval --json`` of ``path`` (its window and tag, its estimators only) and each estimator's
    error CDF at :data:`CDF_POINTS` quantiles."""
    data = load(path)
    if spec.start_s is not None or spec.end_s is not None or spec.tag is not None:
        data = select(data, start_s=spec.start_s, end_s=spec.end_s, tag=spec.tag)
    if spec.estimators:
        missing = sorted(set(spec.estimators) - set(data.estimates))
        if missing:
            raise RecordingError(
                f"no estimates from {', '.join(missing)}; the case ran "
                f"{', '.join(sorted(data.estimates)) or 'none'}"
            )
        keep = set(spec.estimators)
        data = dataclasses.replace(
            data,
            estimates={k: v for k, v in data.estimates.items() if k in keep},
            diagnostics={
                k: v
                for k, v in data.diagnostics.items()
                if not k.startswith("estimator:") or k.split(":", 1)[1] in keep
            },
        )
    evaluation = evaluate_data(data)
    chosen = {"from_s": spec.start_s, "to_s": spec.end_s, "tag": spec.tag}
    if any(v is not None for v in chosen.values()):  # as ``eval --from --to --tag`` says it
        selection = {k: v for k, v in chosen.items() if v is not None}
        evaluation = dataclasses.replace(evaluation, selection=selection)
    result = evaluation.to_json()
    shares = np.linspace(0.0, 1.0, CDF_POINTS)
    cdf = {
        name: [round(float(v), 6) for v in np.quantile(errors, shares)]
        for name, (_, errors) in sorted(error_series(data, evaluation.passes or None).items())
        if errors.size
    }
    return {"eval": result, "cdf": cdf}


__all__ = ["CaseTask", "ScoreSpec", "case_key", "effective_config", "fingerprint", "run_case"]

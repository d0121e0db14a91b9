"""A study run: its inputs made ready (imports converted and calibrations found once, each
cached by content), each case's key looked up in the cache, the rest run on an engine (a local
process pool, or a Dask cluster), each result cached as it arrives.

Nothing is lost to an interruption: a result is in the cache the moment it arrives, so Ctrl-C
and the same command again run only what is missing. A case that fails is reported with its
error and stops nothing else; it is not cached, so the next run tries it again.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from augbot.errors import AugbotError, ConfigError
from augbot.study.cases import (
    CaseTask,
    ScoreSpec,
    case_key,
    effective_config,
    file_sha256,
    fingerprint,
)
from augbot.study.engines import Done, Engine
from augbot.study.spec import Case, Input, StudyFile, cases

log = logging.getLogger(__name__)


@dataclass(slots=True)
class Outcome:
    """How one case ended: its task (None when it could not even be made ready), its result,
    or its error; whether the result came from the cache."""

    case: Case
    task: CaseTask | None = None
    result: dict[str, Any] | None = None
    error: str = ""
    cached: bool = False


@dataclass(slots=True)
class StudyRun:
    """Every case's outcome, in the study's order, and how the run went."""

    study: StudyFile
    outcomes: list[Outcome]
    engine: str
    seconds: float = 0.0
    interrupted: bool = False
    version: str = field(default_factory=fingerprint)

    def count(self, what: str) -> int:
        if what == "failed":
            return sum(1 for o in self.outcomes if o.error)
        if what == "cached":
            return sum(1 for o in self.outcomes if o.cached)
        if what == "computed":
            return sum(1 for o in self.outcomes if o.result is not None and not o.cached)
        if what == "missing":
            return sum(1 for o in self.outcomes if o.result is None and not o.error)
        raise ValueError(what)


class Cache:
    """Results by key, one JSON file each, under ``DIR/cache`` (written whole or not at all);
    imports and calibration fragments beside them."""

    def __init__(self, out: Path) -> None:
        self.folder = out / "cache"
        for sub in ("cases", "imports", "calibrations"):
            (self.folder / sub).mkdir(parents=True, exist_ok=True)

    def path(self, kind: str, key: str, suffix: str) -> Path:
        return self.folder / kind / f"{key}{suffix}"

    def get(self, key: str) -> dict[str, Any] | None:
        path = self.path("cases", key, ".json")
        try:
            data: dict[str, Any] = json.loads(path.read_text(encoding="utf-8"))
        except FileNotFoundError:
            return None
        except (OSError, ValueError) as exc:
            log.warning("%s: unreadable cached result (%s); running the case again", path, exc)
            return None
        return data

    def has(self, key: str) -> bool:
        """Whether a result for ``key`` is cached (readable or not: :meth:`get` says)."""
        return self.path("cases", key, ".json").is_file()

    def put(self, key: str, result: dict[str, Any]) -> None:
        write_atomic(self.path("cases", key, ".json"), json.dumps(result, sort_keys=True))


def write_atomic(path: Path, text: str) -> None:
    """``text`` into ``path``, all of it or (interrupted) nothing."""
    partial = path.with_name(f".{path.name}.{os.getpid()}.partial")
    partial.write_text(text, encoding="utf-8")
    os.replace(partial, path)


def _digest(*parts: str) -> str:
    return hashlib.sha256("\0".join(parts).encode()).hexdigest()


def _tree_sha256(path: Path) -> str:
    """The content of a file, or of every file under a folder (names included)."""
    if path.is_file():
        return file_sha256(path)
    return _digest(
        *(f"{p.relative_to(path)}={file_sha256(p)}" for p in sorted(path.rglob("*")) if p.is_file())
    )


def imported(study: StudyFile, source: Input, cache: Cache) -> Path:
    """The recording an import input converts to, converted now unless the cache has it."""
    spec = source.imported
    if spec is None:
        raise ValueError(f"{source.name} is no import")
    folders: list[Path] = []
    if spec.spec:
        spec_path = study.resolve(spec.spec)
        given = [spec.data] if isinstance(spec.data, str) else spec.data
        folders = [study.resolve(d) for d in given if d] or [spec_path.parent]
        key = _digest(
            "csv",
            _tree_sha256(spec_path),
            *map(_tree_sha256, folders),
            str(spec.from_s),
            str(spec.to_s),
            fingerprint(),
        )
    else:
        bag = study.resolve(spec.bag)
        mapping = study.resolve(spec.map) if spec.map else None
        key = _digest(
            "bag", _tree_sha256(bag), _tree_sha256(mapping) if mapping else "", fingerprint()
        )
    out = cache.path("imports", key, ".mcap")
    if out.is_file():
        return out
    log.info("study: importing %s", source.name)
    partial = out.with_name(f".{out.name}.{os.getpid()}.partial.mcap")
    if spec.spec:
        from augbot.importers.tabular import import_csv  # noqa: PLC0415 - only when importing

        data = (
            folders[0]
            if len(folders) == 1
            else _joined(folders, cache.path("imports", key, ".data"))
        )
        import_csv(spec_path, partial, data_dir=data, start_s=spec.from_s, end_s=spec.to_s)
    else:
        from augbot.importers.rosbag import import_bag, load_map  # noqa: PLC0415

        mapped, folder = load_map(mapping) if mapping else (None, None)
        import_bag(bag, partial, None, mapped, folder)
    os.replace(partial, out)
    return out


def _joined(folders: list[Path], into: Path) -> Path:
    """One folder holding (as links) the files of ``folders``. A name in two of them with other
    content is taken from the first, and said (the spec reads only the files it names)."""
    into.mkdir(exist_ok=True)
    for folder in folders:
        for path in sorted(p for p in folder.iterdir() if p.is_file()):
            link = into / path.name
            if not link.is_symlink():
                link.symlink_to(path.resolve())
            elif link.resolve() != path.resolve() and file_sha256(link) != file_sha256(path):
                log.info("study: %s is in %s and %s with other content; the import takes the "
                         "first", path.name, link.resolve().parent, folder)  # fmt: skip
    return into


def calibration(recording: Path, recording_sha256: str, cache: Cache, name: str) -> Path:
    """The calibration fragment ``augbot calibrate`` finds in ``recording`` (input ``name``, its
    content's hash ``recording_sha256``), cached."""
    out = cache.path("calibrations", _digest(recording_sha256, fingerprint()), ".toml")
    if not out.is_file():
        from augbot.analysis.calibration import calibrate  # noqa: PLC0415

        log.info("study: calibrating on %s", name)
        write_atomic(out, calibrate(recording).fragment())
    return out


def prepare(
    study: StudyFile, cache: Cache, extra: Sequence[str] = (), only: str = ""
) -> list[Outcome]:
    """Every case of the study (those matching ``only``), with its task and key, or the error
    that stopped it. Each import is converted, each recording hashed and each calibration found
    once, however many cases share it."""
    found = cases(study, tuple(extra), only, outside=cache.folder.parent)
    score = study.study.score
    spec = ScoreSpec(tuple(score.estimators), score.from_s, score.to_s, score.tag)
    paths: dict[str, Path | AugbotError] = {}
    sums: dict[Path, str] = {}
    fragments: dict[str, Path] = {}

    def recording(source: Input) -> Path:
        if source.name not in paths:
            try:
                paths[source.name] = (
                    imported(study, source, cache) if source.imported else source.path or Path()
                )
            except AugbotError as exc:
                paths[source.name] = exc
        found_path = paths[source.name]
        if isinstance(found_path, AugbotError):
            raise found_path
        return found_path

    def digest(path: Path) -> str:
        if path not in sums:
            sums[path] = file_sha256(path)
        return sums[path]

    def task(case: Case) -> CaseTask:
        source = case.input
        configs = case.configs
        if case.calibrate is not None:
            name = case.calibrate.name
            if name not in fragments:
                path = recording(case.calibrate)
                fragments[name] = calibration(path, digest(path), cache, name)
            configs = (fragments[name], *configs)
        if source.kind == "sim":
            config = effective_config(
                "sim",
                configs=(*source.configs, *configs),
                overrides=(*source.overrides, *case.overrides),
            )
            seed = source.seed or 0
            key = case_key("sim", config, spec, seed=seed, duration_s=source.duration_s)
            return CaseTask(
                key, case.label, "sim", config, spec, seed=seed, duration_s=source.duration_s
            )
        path = recording(source)
        config = effective_config(
            "recording", recording=path, configs=configs, overrides=case.overrides
        )
        key = case_key("recording", config, spec, recording_sha256=digest(path))
        return CaseTask(key, case.label, "recording", config, spec, recording=path,
                        recording_sha256=digest(path))  # fmt: skip

    outcomes = []
    for case in found:
        outcome = Outcome(case)
        outcomes.append(outcome)
        try:
            outcome.task = task(case)
        except AugbotError as exc:
            outcome.error = str(exc)
            log.error("study: case %s cannot run: %s", case.label, exc)  # noqa: TRY400 - said whole
    return outcomes


def run_study(
    study: StudyFile,
    out: Path,
    engine: Engine,
    *,
    extra: Sequence[str] = (),
    only: str = "",
    on_progress: Callable[[StudyRun, int], None] | None = None,
) -> StudyRun:
    """Run every case of ``study`` not in ``out``'s cache on ``engine``; the outcomes. A
    KeyboardInterrupt stops the run with what was done cached (``interrupted``)."""
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ConfigError(f"--out {out}: cannot create the folder: {exc}") from exc
    start = time.perf_counter()
    cache = Cache(out)
    outcomes = prepare(study, cache, extra, only)
    run = StudyRun(study, outcomes, engine.name)
    waiting: dict[str, list[Outcome]] = {}
    for outcome in outcomes:
        if outcome.task is None:
            continue
        held = cache.get(outcome.task.key)
        if held is not None:
            outcome.result, outcome.cached = held, True
        else:
            waiting.setdefault(outcome.task.key, []).append(outcome)
    log.info(
        "study %s: %d cases, %d from the cache, %d to run on %s",
        study.study.name,
        len(outcomes),
        run.count("cached"),
        len(waiting),
        engine.name,
    )
    tasks = [group[0].task for group in waiting.values() if group[0].task is not None]

    def done(finished: Done) -> None:
        if finished.result is not None:  # cached first: a Ctrl-C here leaves neither
            cache.put(finished.key, finished.result)
        for outcome in waiting.pop(finished.key, []):
            if finished.error:
                outcome.error = finished.error
            else:
                outcome.result = finished.result
        state = (
            f"FAILED: {finished.error}"
            if finished.error
            else (f"done in {finished.result['seconds']:.1f} s" if finished.result else "done")
        )
        log.info("study: %s %s", finished.label, state)
        if on_progress is not None:
            on_progress(run, len(waiting))

    if on_progress is not None:
        on_progress(run, len(waiting))
    try:
        if tasks:
            engine.run(tasks, done)
    except KeyboardInterrupt:
        run.interrupted = True
        # what is on disk, which is what the same command again will take (a Ctrl-C can come
        # between a result's arrival and its caching)
        kept = sum(1 for o in outcomes if o.task is not None and cache.has(o.task.key))
        log.warning(
            "study %s interrupted: %d of %d cases have a result (cached in %s); "
            "the same command again runs the other %d",
            study.study.name,
            kept,
            len(outcomes),
            cache.folder,
            len(outcomes) - kept,
        )
    run.seconds = time.perf_counter() - start
    return run


__all__ = ["Cache", "Outcome", "StudyRun", "prepare", "run_study"]

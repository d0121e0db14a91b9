"""The study file: what to run (recordings, imports, simulated scenarios), under which settings
(variants and a parameter grid) and how to score it, and its expansion into cases.

A case is one input under one setting: a replay of a recording (or a simulation of a scenario with
one seed) followed by ``eval``. Paths in a study file are relative to the file itself.
"""

from __future__ import annotations

import fnmatch
import glob
import hashlib
import itertools
import json
import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

from pydantic import Field, model_validator

from augbot.core.settings import Section, parse_override
from augbot.errors import ConfigError
from augbot.importers import load_toml

log = logging.getLogger(__name__)

#: A name a case's label and the outputs' file names are made of.
NAME = r"^[A-Za-z0-9_.-]+$"


class Part(Section):
    """A table of the study file: unknown keys and wrong types are errors."""


class RecordingInput(Part):
    """Recordings to replay: a path or a glob (``recordings/*.mcap``)."""

    path: str
    #: The input's name (default: the file's stem; with a glob, ``name/stem``).
    name: str = Field(default="", pattern=r"^$|" + NAME)
    #: False: not a case of its own, only there for a variant's ``calibrate``.
    cases: bool = True


class ImportInput(Part):
    """A dataset converted once (cached by its files' content) and replayed like a recording:
    ``spec`` for ``augbot import-csv``, or ``bag`` (with ``map``) for ``augbot import-bag``."""

    name: str = Field(pattern=NAME)
    spec: str = ""
    #: The folder the spec's files are in (default: the spec's own folder), or several folders
    #: whose files are taken together (each file name once).
    data: str | list[str] = ""
    bag: str = ""
    map: str = ""
    #: Keep only from/until this many seconds after the first range (``--from``/``--to``).
    from_s: float | None = Field(default=None, ge=0)
    to_s: float | None = Field(default=None, gt=0)
    cases: bool = True

    @model_validator(mode="after")
    def _one_kind(self) -> ImportInput:
        if bool(self.spec) == bool(self.bag):
            raise ValueError("give either spec (import-csv) or bag (import-bag)")
        if self.bag and (self.data or self.from_s is not None or self.to_s is not None):
            raise ValueError("data, from_s and to_s are for a spec (import-csv), not a bag")
        if self.spec and self.map:
            raise ValueError("map is for a bag (import-bag), not a spec")
        return self


class Scenario(Part):
    """A simulated scenario, run once per seed (``augbot run --mode sim --speed max``)."""

    config: str | list[str]
    name: str = Field(default="", pattern=r"^$|" + NAME)
    seeds: list[int] = Field(default=[0], min_length=1)
    #: ``--set`` overrides of the scenario itself (``sim.laps=2``).
    set: list[str] = Field(default_factory=list)
    #: Simulated seconds (default: the scenario's laps).
    duration_s: float | None = Field(default=None, gt=0)

    @model_validator(mode="after")
    def _seeds(self) -> Scenario:
        if any(seed < 0 for seed in self.seeds) or len(set(self.seeds)) != len(self.seeds):
            raise ValueError("seeds: integers >= 0, each once")
        return self


class Variant(Part):
    """Settings laid over each input's own (the recording's stored config, the scenario's)."""

    name: str = Field(pattern=NAME)
    config: list[str] = Field(default_factory=list)
    set: list[str] = Field(default_factory=list)
    #: An input (recording or import) to calibrate on (``augbot calibrate``); the fragment it
    #: finds is laid over each input's settings, under this variant's own.
    calibrate: str = ""
    #: The inputs this variant applies to (default: every input that makes cases).
    inputs: list[str] = Field(default_factory=list)


class Score(Part):
    """What ``eval`` scores in every case."""

    #: The estimators in the results (default: every one the case ran).
    estimators: list[str] = Field(default_factory=list)
    from_s: float | None = Field(default=None, ge=0)
    to_s: float | None = Field(default=None, gt=0)
    tag: str | None = None


class Study(Part):
    """A study file."""

    name: str = Field(pattern=NAME)
    description: str = ""
    recordings: list[RecordingInput] = Field(default_factory=list)
    imports: list[ImportInput] = Field(default_factory=list)
    scenarios: list[Scenario] = Field(default_factory=list)
    variants: list[Variant] = Field(default_factory=lambda: [Variant(name="default")])
    #: Dotted config key → the values to try; every variant runs at every point of the grid.
    grid: dict[str, list[bool | int | float | str]] = Field(default_factory=dict)
    score: Score = Field(default_factory=Score)


@dataclass(frozen=True, slots=True)
class Input:
    """One thing cases start from: a recording (imported first, for an import) or one seed of a
    scenario."""

    name: str
    kind: Literal["recording", "sim"]
    #: The recording (for an import: None until it is converted).
    path: Path | None = None
    imported: ImportInput | None = None
    #: A scenario's config files and overrides, its seed and duration.
    configs: tuple[Path, ...] = ()
    overrides: tuple[str, ...] = ()
    seed: int | None = None
    duration_s: float | None = None
    cases: bool = True


@dataclass(frozen=True, slots=True)
class Case:
    """One input under one setting (a variant at one point of the grid)."""

    input: Input
    variant: str
    configs: tuple[Path, ...]
    overrides: tuple[str, ...]
    #: The input (a recording or import) the variant calibrates on, if any.
    calibrate: Input | None = None

    @property
    def label(self) -> str:
        return f"{self.input.name}/{self.variant}"


@dataclass(frozen=True, slots=True)
class StudyFile:
    """A study as read: its model, where it is, its text and that text's hash."""

    study: Study
    path: Path
    text: str

    @property
    def folder(self) -> Path:
        return self.path.parent

    @property
    def sha256(self) -> str:
        return hashlib.sha256(self.text.encode()).hexdigest()

    def resolve(self, relative: str) -> Path:
        return (self.folder / relative).resolve()


def load_study(path: Path) -> StudyFile:
    """The study at ``path``; a :class:`ConfigError` naming the file and key otherwise."""
    study = load_toml(path, Study, "study file")
    text = path.read_text(encoding="utf-8")
    return StudyFile(study, path.resolve(), text)


def inputs(study: StudyFile, outside: Path | None = None) -> list[Input]:
    """Every input of the study, named uniquely; a missing file or an empty glob is an error.
    A glob takes nothing under ``outside`` (the study's output: its cached imports are
    recordings too, and a rerun would take them for inputs)."""
    found: list[Input] = []
    out = outside.resolve() if outside is not None else None
    for item in study.study.recordings:
        pattern = str(study.resolve(item.path))
        paths = (
            sorted(Path(p) for p in glob.glob(pattern, recursive=True))
            if glob.has_magic(pattern)
            else [Path(pattern)]
        )
        if out is not None and glob.has_magic(pattern):
            kept = [p for p in paths if not p.resolve().is_relative_to(out)]
            if len(kept) < len(paths):
                log.info("study: recordings %s: %d file(s) under the output folder %s left out",
                         item.path, len(paths) - len(kept), out)  # fmt: skip
            paths = kept
        if not paths or not all(p.is_file() for p in paths):
            missing = next((p for p in paths if not p.is_file()), pattern)
            raise ConfigError(
                f"{study.path}: recordings: {item.path}: no such recording ({missing})"
            )
        for p in paths:
            name = item.name or p.stem
            if len(paths) > 1:
                name = f"{item.name}.{p.stem}" if item.name else p.stem
            found.append(Input(name, "recording", path=p, cases=item.cases))
    for imported in study.study.imports:
        data = [imported.data] if isinstance(imported.data, str) else imported.data
        named = [("spec", imported.spec), ("bag", imported.bag), ("map", imported.map)]
        for key, value in [*named, *(("data", d) for d in data)]:
            if value and not study.resolve(value).exists():
                raise ConfigError(
                    f"{study.path}: imports {imported.name}: {key} {value}: no such file or folder"
                )
        found.append(Input(imported.name, "recording", imported=imported, cases=imported.cases))
    for scenario in study.study.scenarios:
        files = [scenario.config] if isinstance(scenario.config, str) else scenario.config
        configs = tuple(study.resolve(f) for f in files)
        for config in configs:
            if not config.is_file():
                raise ConfigError(f"{study.path}: scenarios: {config}: no such config file")
        stem = scenario.name or configs[0].stem
        found.extend(
            Input(
                f"{stem}.seed{seed}",
                "sim",
                configs=configs,
                overrides=tuple(scenario.set),
                seed=seed,
                duration_s=scenario.duration_s,
            )
            for seed in scenario.seeds
        )
    names = [i.name for i in found]
    twice = sorted({n for n in names if names.count(n) > 1})
    if twice:
        raise ConfigError(
            f"{study.path}: two inputs are named {', '.join(twice)}: give each a name"
        )
    return found


def grid_points(study: Study) -> list[tuple[str, tuple[str, ...]]]:
    """Each point of the grid: its label (``gate_sigma=3,range_std_m=0.1``; "" without a grid)
    and its ``--set`` overrides."""
    if not study.grid:
        return [("", ())]
    keys = list(study.grid)
    for key in keys:
        if not study.grid[key]:
            raise ConfigError(f"grid.{key}: no values to try")
    points = []
    for values in itertools.product(*(study.grid[k] for k in keys)):
        sets = tuple(f"{k}={_toml(v)}" for k, v in zip(keys, values, strict=True))
        label = ",".join(f"{k.rsplit('.', 1)[-1]}={v}" for k, v in zip(keys, values, strict=True))
        points.append((label, sets))
    return points


def _toml(value: bool | float | str) -> str:
    """``value`` as a TOML value, as ``--set`` reads it."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, str):
        return json.dumps(value)
    return repr(value)


def cases(
    study: StudyFile, extra: tuple[str, ...] = (), only: str = "", outside: Path | None = None
) -> list[Case]:
    """Every case: each input that makes cases, under each variant that applies to it, at every
    point of the grid; ``extra`` ``--set`` overrides laid over them all; with ``only``, the
    cases whose label (``input/variant``) matches that shell pattern."""
    found = inputs(study, outside)
    by_name = {i.name: i for i in found}
    variants = study.study.variants
    names = [v.name for v in variants]
    if len(set(names)) != len(names):
        raise ConfigError(f"{study.path}: variants: two are named alike")
    for text in extra:
        parse_override(text)
    calibrated_on: dict[str, Input] = {}  # variant → the input it calibrates on
    for variant in variants:
        for name in variant.inputs:
            if name not in by_name:
                raise ConfigError(
                    f"{study.path}: variants {variant.name}: inputs: no input "
                    f"{name!r}; there are {', '.join(by_name)}"
                )
        if variant.calibrate:
            target = by_name.get(variant.calibrate)
            if target is None or target.kind != "recording":
                raise ConfigError(
                    f"{study.path}: variants {variant.name}: calibrate: "
                    f"{variant.calibrate!r} is no recording or import of the "
                    "study"
                )
            calibrated_on[variant.name] = target
        for text in variant.set:
            parse_override(text)
        for config in variant.config:
            if not study.resolve(config).is_file():
                raise ConfigError(
                    f"{study.path}: variants {variant.name}: config {config}: no such file"
                )
    out: list[Case] = []
    for source in (i for i in found if i.cases):
        for variant in variants:
            if variant.inputs and source.name not in variant.inputs:
                continue
            if variant.calibrate and source.kind == "sim":
                raise ConfigError(
                    f"{study.path}: variants {variant.name} calibrates on a "
                    f"recording, and cannot apply to the scenario {source.name}: "
                    "name its inputs"
                )
            configs = tuple(study.resolve(c) for c in variant.config)
            for label, sets in grid_points(study.study):
                name = f"{variant.name}[{label}]" if label else variant.name
                overrides = (*variant.set, *sets, *extra)
                out.append(Case(source, name, configs, overrides, calibrated_on.get(variant.name)))
    if not out:
        raise ConfigError(f"{study.path}: no case to run: give recordings, imports or scenarios")
    if only:
        chosen = [c for c in out if fnmatch.fnmatchcase(c.label, only)]
        if not chosen:
            raise ConfigError(
                f"--only {only!r}: no case matches; the cases are "
                f"{', '.join(repr(c.label) for c in out[:6])}"
                f"{', ...' if len(out) > 6 else ''}"
            )
        return chosen
    return out


def describe(study: StudyFile) -> dict[str, Any]:
    """The study as every output names it: its file, name, text's hash and text."""
    return {
        "file": str(study.path),
        "name": study.study.name,
        "sha256": study.sha256,
        "text": study.text,
    }

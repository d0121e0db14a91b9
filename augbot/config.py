"""Configuration: the root model, gathered from the parts, read from TOML with ``--set
section.key=value`` overrides.

The root, :class:`Config`, is :class:`~augbot.core.settings.BaseConfig` (the settings every part
shares: the room, the simulated world, the devices, the sinks) with each registered estimator's
own section under ``[estimators]``, gathered from the estimator registry
(:func:`augbot.estimators.settings_models`): an estimator's settings live beside it, and adding
one changes nothing here.

The model defaults are the original AugBot's simulation numbers (``configs/sim.toml`` spells them
out); ``configs/robot.toml`` holds the original robot set-up. Unknown keys and wrong types are
errors that name the file (or the ``--set`` flag), the dotted key and what was expected, so
nothing starts on a bad configuration.
"""

from __future__ import annotations

import functools
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any, Self

from pydantic import BaseModel, create_model, model_validator

from augbot.core.settings import (
    BaseConfig,
    EstimatorSettings,
    EstimatorsShared,
    Section,
    apply_override,
    merged,
    parse_override,
    read_toml,
    validated,
)
from augbot.estimators import ESTIMATORS, settings_models

__all__ = ["Config", "config_keys", "config_model", "load_config", "parse_override"]


def estimators_model(models: Mapping[str, type[EstimatorSettings]]) -> type[EstimatorsShared]:
    """``[estimators]``: the keys every estimator shares, and a section per estimator."""
    fields: dict[str, Any] = {name: (model, model()) for name, model in models.items()}
    return create_model(
        "EstimatorsConfig",
        __base__=EstimatorsShared,
        __module__=__name__,
        __doc__=EstimatorsShared.__doc__,
        **fields,
    )


#: The estimators' settings the root was built with, gathered once.
_BUILT_WITH = tuple(settings_models(ESTIMATORS).items())

if TYPE_CHECKING:
    EstimatorsConfig = EstimatorsShared
else:
    EstimatorsConfig = estimators_model(dict(_BUILT_WITH))


class Config(BaseConfig):
    """The whole configuration of one augbot process."""

    estimators: EstimatorsConfig = EstimatorsConfig()

    def simulated(self) -> Self:
        """This config as a simulation runs it: each estimator's section as its
        :meth:`~augbot.core.settings.EstimatorSettings.simulated` says (a dead reckoning left
        unconfigured takes the simulated square's start and speed)."""
        changed = {
            name: simulated
            for name, section in self.estimators.sections().items()
            if (simulated := section.simulated(self)) is not section
        }
        if not changed:
            return self
        estimators = self.estimators.model_copy(update=changed)
        return self.model_copy(update={"estimators": estimators})

    @model_validator(mode="after")
    def _sections_fit(self) -> Self:
        for name, section in self.estimators.sections().items():
            try:
                section.check(self)
            except ValueError as exc:
                raise ValueError(f"estimators.{name}.{exc}") from exc
        return self


@functools.cache
def _root(models: tuple[tuple[str, type[EstimatorSettings]], ...]) -> type[Config]:
    if models == _BUILT_WITH:
        return Config
    estimators = estimators_model(dict(models))
    return create_model(
        "Config",
        __base__=Config,
        __module__=__name__,
        __doc__=Config.__doc__,
        estimators=(estimators, estimators()),
    )


def config_model() -> type[Config]:
    """The root model for the estimators registered now: :class:`Config`, or (with an
    estimator registered since, a toy in a test, say) the same with that one's section."""
    return _root(tuple(settings_models(ESTIMATORS).items()))


def load_config(
    path: Path | str | Sequence[Path | str] | None = None,
    overrides: Iterable[str] = (),
    *,
    base: Mapping[str, Any] | None = None,
    base_origin: str = "",
) -> Config:
    """The configuration from ``path`` (built-in defaults when None) with ``overrides`` applied.

    Several paths are read in order, each laid over the ones before it (a scenario, then a
    calibration fragment); each is checked on its own first, so an error names its file. ``base``
    (a recording's stored config, say; named ``base_origin`` in errors) lies under them all.
    """
    model = config_model()
    paths = [] if path is None else [path] if isinstance(path, str | Path) else list(path)
    data: dict[str, Any] = {}
    origins = []
    if base is not None:
        validated(model, base, base_origin or "the base config")
        data = dict(base)
        origins.append(base_origin or "the base config")
    for item in paths:
        fragment = read_toml(Path(item))
        validated(model, fragment, str(item))
        data = merged(data, fragment)
    origin = " + ".join([*origins, *(str(p) for p in paths)]) or "built-in defaults"
    if len(paths) + len(origins) > 1:
        validated(model, data, origin)
    parsed = [(text, *parse_override(text)) for text in overrides]
    for text, key_path, value in parsed:
        apply_override(data, key_path, value, f"--set {text}")
    if not parsed:
        return validated(model, data, origin)
    flags = " ".join(f"--set {text}" for text, _, _ in parsed)
    return validated(model, data, f"{origin} with {flags}")


def config_keys(model: type[BaseModel] | None = None, prefix: str = "") -> Sequence[str]:
    """Every dotted key the configuration accepts (for help text and error hints)."""
    keys: list[str] = []
    for name, field in (model or config_model()).model_fields.items():
        annotation = field.annotation
        if isinstance(annotation, type) and issubclass(annotation, Section):
            keys.extend(config_keys(annotation, f"{prefix}{name}."))
        else:
            keys.append(prefix + name)
    return keys

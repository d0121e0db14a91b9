"""Importers: other tools' logs and datasets turned into augbot recordings."""

from __future__ import annotations

import tomllib
from pathlib import Path
from typing import TYPE_CHECKING, TypeVar

from pydantic import BaseModel, ValidationError

from augbot.errors import ConfigError
from augbot.messages import Anchor, AnchorConfig, UwbFrame

if TYPE_CHECKING:
    from augbot.config import Config

M = TypeVar("M", bound=BaseModel)


def load_toml(path: Path, model: type[M], what: str) -> M:
    """The ``what`` (an import spec, a bag map) at ``path``, as ``model``; a
    :class:`ConfigError` naming the file and the key otherwise."""
    try:
        data = tomllib.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError as exc:
        raise ConfigError(f"{path}: no such {what}") from exc
    except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError) as exc:
        raise ConfigError(f"{path}: cannot read the {what}: {exc}") from exc
    try:
        return model.model_validate(data)
    except ValidationError as exc:
        first = exc.errors()[0]
        key = ".".join(str(p) for p in first["loc"]) or "<top level>"
        raise ConfigError(f"{path}: {key}: {first['msg']}") from None


def import_metadata(config: Config, source: str, data_mode: str) -> dict[str, str]:
    """An imported recording's run metadata: its config (the data's too) and its source."""
    described = config.model_dump_json()
    return {"mode": "import", "data_mode": data_mode, "config": described,
            "data_config": described, "source": source}  # fmt: skip


class AnchorLayout:
    """The anchors a log's frames name, announced as an :class:`AnchorConfig` when they change."""

    def __init__(self) -> None:
        self._seen: dict[str, Anchor] = {}

    @property
    def seen(self) -> dict[str, Anchor]:
        """Every anchor the frames have named so far, where it was last."""
        return dict(self._seen)

    def update(self, frame: UwbFrame) -> AnchorConfig | None:
        """The new layout if ``frame`` shows an anchor not seen before, or one that moved."""
        new = {r.anchor_id: Anchor(r.anchor_id, r.position) for r in frame.ranges}
        if all(self._seen.get(k) == v for k, v in new.items()):
            return None
        self._seen.update(new)
        return AnchorConfig(frame.stamp_ns, tuple(self._seen.values()))

"""Importers: other tools' logs and datasets turned into augbot recordings."""

from __future__ import annotations

from augbot.messages import Anchor, AnchorConfig, UwbFrame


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

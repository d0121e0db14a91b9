"""The Foxglove layout shipped as ``configs/foxglove/augbot.json``, for recordings and the live
view alike (both carry the same topics).

On the left a 3D panel, top-down on the ``room`` frame: the room, anchors, range circles, each
estimator's pose, trail and ellipse, the ground truth. On the right: each estimator's error
against ground truth (when the data has one), each anchor's range (a series per anchor id, from
the data: any anchors), and the /diagnostics counters, the latest of any part and a tab per
estimator. It names every estimator augbot has, so it fits any config (an estimator that does
not run leaves its series empty). Built with the layout types of Foxglove's SDK (the ``live``
extra); regenerate the file with ``python -m augbot.analysis.layout configs/foxglove/augbot.json``
(a test checks that it is current).
"""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Any

from augbot.estimators import ESTIMATORS
from augbot.recording.foxglove import (
    ANCHORS_TOPIC,
    ERROR_PREFIX,
    FRAME,
    PALETTE,
    POSE_PREFIX,
    RANGES_TOPIC,
    ROOM_TOPIC,
    SCENE_PREFIX,
    Color,
    color_of,
    sdk_module,
)
from augbot.topics import DIAGNOSTICS, UWB


def _layouts() -> Any:
    return sdk_module("foxglove.layouts", "python -m augbot.analysis.layout")


def _hex(color: Color) -> str:
    return "#" + "".join(f"{round(c * 255):02x}" for c in (color.r, color.g, color.b))


def build_layout() -> str:
    """The layout's JSON."""
    fl = _layouts()
    estimators = list(ESTIMATORS)
    topics: dict[str, Any] = {
        ROOM_TOPIC: fl.BaseRendererSceneUpdateTopicSettings(visible=True),
        ANCHORS_TOPIC: fl.BaseRendererSceneUpdateTopicSettings(visible=True),
        RANGES_TOPIC: fl.BaseRendererSceneUpdateTopicSettings(visible=True),
        POSE_PREFIX + "ground_truth": fl.BaseRendererPoseTopicSettings(
            visible=True, type="arrow", color=_hex(PALETTE["ground_truth"]),
            arrow_scale=(0.4, 0.1, 0.1)),
    }  # fmt: skip
    for name in estimators:
        color = _hex(color_of(name))
        topics[POSE_PREFIX + name] = fl.BaseRendererPoseTopicSettings(
            visible=True, type="arrow", color=color, arrow_scale=(0.3, 0.08, 0.08)
        )
        topics[SCENE_PREFIX + name] = fl.BaseRendererSceneUpdateTopicSettings(visible=True)
    scene = fl.ThreeDeePanel(
        title="room",
        config=fl.ThreeDeeConfig(
            follow_tf=FRAME, follow_mode="follow-none", topics=topics,
            camera_state=fl.ThreeDeeCameraState(perspective=False, distance=20.0),
            layers={"grid": fl.BaseRendererGridLayerSettings(visible=True, frame_id=FRAME,
                                                             size=20, divisions=20)},
        ),
    )  # fmt: skip
    errors = fl.PlotPanel(
        title="error against ground truth (m)",
        config=fl.PlotConfig(
            paths=[fl.PlotSeries(value=f"{ERROR_PREFIX}{name}.error_m", label=name,
                                 color=_hex(color_of(name)), show_line=True)
                   for name in estimators],
            min_y_value=0, show_legend=True, legend_display="top",
        ),
    )  # fmt: skip
    ranges = fl.PlotPanel(
        title="range to each anchor (m)",
        config=fl.PlotConfig(
            paths=[fl.PlotSeries(value=f"{UWB.name}.ranges", dynamic_label_field="anchor_id",
                                 dynamic_value_field="range_m", show_line=True)],
            min_y_value=0, show_legend=True, legend_display="top",
        ),
    )  # fmt: skip
    latest = fl.TabItem(title="latest", content=fl.TablePanel(
        config=fl.TableConfig(topic_path=DIAGNOSTICS.name)))  # fmt: skip
    diagnostics = fl.TabContainer(
        tabs=[latest, *(
            fl.TabItem(title=name, content=fl.TablePanel(config=fl.TableConfig(
                topic_path=f'{DIAGNOSTICS.name}{{component=="estimator:{name}"}}.counters')))
            for name in estimators
        )]
    )  # fmt: skip
    right = fl.SplitContainer(
        direction="column",
        items=[fl.SplitItem(proportion=1, content=errors),
               fl.SplitItem(proportion=1, content=ranges),
               fl.SplitItem(proportion=1, content=diagnostics)],
    )  # fmt: skip
    layout = fl.Layout(
        content=fl.SplitContainer(
            direction="row",
            items=[fl.SplitItem(proportion=3, content=scene),
                   fl.SplitItem(proportion=2, content=right)],
        )
    )  # fmt: skip
    text: str = layout.to_json()
    return text


def main(argv: list[str] | None = None) -> int:
    """Write the layout to the file named on the command line."""
    args = sys.argv[1:] if argv is None else argv
    if len(args) != 1:
        print("usage: python -m augbot.analysis.layout FILE.json", file=sys.stderr)
        return 2
    Path(args[0]).write_text(json.dumps(json.loads(build_layout()), indent=1) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

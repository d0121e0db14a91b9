"""augbot's layers, bottom first: a package imports only its own layer and those below it.

This is DESIGN.md's "Layers" as a table: ``tests/test_architecture.py`` holds the import graph to
it and the docs' parts page is generated from it, so the two cannot disagree.
"""

from __future__ import annotations

from typing import Final, NamedTuple


class Layer(NamedTuple):
    """One layer: what it is for, and the packages (or top-level modules) in it."""

    role: str
    packages: tuple[str, ...]


LAYERS: Final[tuple[Layer, ...]] = (
    Layer("pure: records, topics, errors, device codecs, geometry (no I/O, no asyncio)",
          ("errors", "ids", "messages", "topics", "codecs", "geometry", "layers")),
    Layer("the core every part uses: the settings models parts share, the bus, the part base "
          "class and the registries' entry type, the clock, pacing and progress", ("core",)),
    Layer("recordings (storage, reader, writer), the simulator's world, the drive (PID, "
          "AlphaBot2)", ("recording", "sim", "drive")),
    Layer("parts: sources, estimators, sinks", ("sources", "estimators", "sinks")),
    Layer("the root config (gathered from the parts), a run's assembly and supervisor, "
          "analysis, importers, studies, the config reference",
          ("config", "runtime", "analysis", "importers", "study", "config_docs")),
    Layer("the command line and the benchmarks", ("cli", "bench", "__main__")),
)  # fmt: skip


def layer_of(package: str) -> int:
    """The layer (0 = bottom) of ``package``; a KeyError for one no layer names."""
    for index, layer in enumerate(LAYERS):
        if package in layer.packages:
            return index
    raise KeyError(package)

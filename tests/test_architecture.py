"""The architecture holds: parts join a run through the registries alone; layers import down."""

from __future__ import annotations

import ast
import asyncio
from pathlib import Path

import pytest

from augbot import estimators, runtime, sinks, sources
from augbot.config import config_model, load_config
from augbot.config_docs import rows
from augbot.core.parts import Entry
from augbot.errors import ConfigError
from augbot.estimators import create_estimator, enabled_estimators
from augbot.layers import LAYERS, layer_of
from tests.toy_parts import TOY_MESSAGES, ToySink

PACKAGE = Path(__file__).resolve().parent.parent / "augbot"


def test_a_toy_source_and_sink_run_through_the_registries_alone(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    monkeypatch.setitem(sources.SOURCES, "toy", Entry("tests.toy_parts:ToySource", None))
    monkeypatch.setitem(sinks.SINKS, "toy", Entry("tests.toy_parts:ToySink", None))
    ToySink.instances.clear()
    options = runtime.Options(mode="sim", duration_s=3, speed=float("inf"), progress=False)
    graph = runtime.build_graph(load_config(None, ["sim.uwb.noise_std=0"]), options)
    names = [node.name for node in graph.nodes]
    assert "source:toy" in names and "sink:toy" in names
    assert asyncio.run(runtime.Supervisor(graph).run()) == 0

    [sink] = ToySink.instances
    toy = [m for t, m in sink.got if t == "/diagnostics" and m.component == "toy"]
    assert [m.message for m in toy] == [f"toy {k}" for k in range(1, TOY_MESSAGES + 1)]
    frames = [m for t, m in sink.got if t == "/uwb"]
    estimates = [m for t, m in sink.got if t == "/estimate/least_squares"]
    assert len(frames) == 30  # 3 s of 10 Hz frames, the first at 0.1 s
    assert [e.stamp_ns for e in estimates] == [f.stamp_ns for f in frames]
    assert sink.closes == 1
    assert sink.counters == {"messages": len(sink.got)}


def test_a_toy_estimator_with_settings_joins_through_its_module_and_registry_line_alone(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path
) -> None:
    """Its settings model is in its module; nothing else names it, yet its keys are read from a
    TOML file and ``--set``, checked, run in a simulation and in the generated reference."""
    monkeypatch.setitem(
        estimators.ESTIMATORS, "toy", Entry("tests.toy_parts:ToyEstimator", "estimators.toy")
    )
    path = tmp_path / "toy.toml"
    path.write_text("[estimators.toy]\nscale = 2.5\n", encoding="utf-8")
    config = load_config(path, ["estimators.toy.offset_m=-1.25", "sim.uwb.noise_std=0"])
    toy = create_estimator("toy", config)
    assert (toy.scale, toy.offset) == (2.5, -1.25)  # type: ignore[attr-defined]
    assert enabled_estimators(config)[-1] == "toy"

    with pytest.raises(ConfigError, match=r"--set estimators.toy.scael=1.*unknown key 'estimators"
                       r"\.toy\.scael'"):  # fmt: skip
        load_config(path, ["estimators.toy.scael=1"])
    with pytest.raises(ConfigError, match=r"estimators\.toy\.offset_m: .*less than or equal to 10"):
        load_config(path, ["estimators.toy.offset_m=11"])

    documented = {row.key: row for row in rows(config_model())}
    assert documented["estimators.toy.scale"][1:] == ("1", "What each range counts for (m).")
    assert documented["estimators.toy.offset_m"].meaning == "Where the toy's y sits (m)."

    ToySink.instances.clear()
    monkeypatch.setitem(sinks.SINKS, "toy", Entry("tests.toy_parts:ToySink", None))
    options = runtime.Options(mode="sim", duration_s=2, speed=float("inf"), progress=False)
    assert asyncio.run(runtime.Supervisor(runtime.build_graph(config, options)).run()) == 0
    [sink] = ToySink.instances
    frames = [m for t, m in sink.got if t == "/uwb"]
    made = [m for t, m in sink.got if t == "/estimate/toy"]
    assert len(frames) == 20
    assert [(e.position.x, e.position.y) for e in made] == [
        (len(f.ranges) * 2.5, -1.25) for f in frames
    ]


def test_a_registry_line_for_a_missing_module_names_it() -> None:
    with pytest.raises(ConfigError, match=r"no_such_module.*cannot be imported.*augbot\[toy\]"):
        Entry("augbot.no_such_module:Thing", extra="toy").load()


def imports_of(path: Path) -> set[str]:
    """Every module ``path`` imports (absolute names), wherever in the file."""
    found: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
        if isinstance(node, ast.Import):
            found.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module and not node.level:
            found.add(node.module)
            found.update(f"{node.module}.{alias.name}" for alias in node.names)
    return found


def package_of(path: Path) -> str:
    """``augbot/sinks/mqtt.py`` → ``sinks``; ``augbot/config.py`` → ``config``."""
    parts = path.relative_to(PACKAGE).with_suffix("").parts
    return parts[0]


def package_graph() -> dict[str, dict[str, str]]:
    """Package → the augbot packages it imports (anywhere in a file: at the top, inside a
    function or under TYPE_CHECKING), each with one file that does."""
    graph: dict[str, dict[str, str]] = {}
    for path in sorted(PACKAGE.rglob("*.py")):
        source = package_of(path)
        if source == "__init__":
            continue
        edges = graph.setdefault(source, {})
        for name in imports_of(path):
            parts = name.split(".")
            if parts[0] == "augbot" and len(parts) > 1 and parts[1] != source:
                target = parts[1]
                if (PACKAGE / target).is_dir() or (PACKAGE / f"{target}.py").is_file():
                    edges.setdefault(target, path.relative_to(PACKAGE.parent).as_posix())
    return graph


def test_every_package_has_a_layer() -> None:
    placed = {name for layer in LAYERS for name in layer.packages}
    packages = set(package_graph())
    assert packages - placed == set(), "give these packages a layer in DESIGN.md and here"
    assert len(packages) >= 18


def test_layers_import_only_down() -> None:
    """No package imports one from a layer above its own (DESIGN.md, "Layers")."""
    upward = [
        f"{source} (layer {layer_of(source) + 1}) imports {target} "
        f"(layer {layer_of(target) + 1}) in {where}"
        for source, edges in package_graph().items()
        for target, where in edges.items()
        if layer_of(target) > layer_of(source)
    ]
    assert not upward, upward


def test_the_package_graph_has_no_cycle() -> None:
    """Not even through an import inside a function: that is a cycle too."""
    graph = package_graph()
    cycles: list[list[str]] = []

    def walk(node: str, path: list[str]) -> None:
        for target in graph.get(node, {}):
            if target in path:
                cycles.append([*path[path.index(target) :], target])
            elif target not in done:
                walk(target, [*path, target])
        done.add(node)

    done: set[str] = set()
    for start in sorted(graph):
        if start not in done:
            walk(start, [start])
    assert not cycles, [" -> ".join(c) for c in cycles]


def test_the_core_imports_no_part_and_no_assembly() -> None:
    """``augbot.core`` is the floor: the parts import it, it imports none of them."""
    above = {"sources", "sinks", "estimators", "runtime", "recording", "sim", "drive", "cli"}
    wrong = set(package_graph()["core"]) & above
    assert not wrong, f"augbot.core imports {sorted(wrong)}"


def test_the_graph_finds_an_upward_import_hidden_in_a_function(tmp_path: Path) -> None:
    """The check can fail: an import inside a function body is found like one at the top."""
    hidden = tmp_path / "hidden.py"
    hidden.write_text("def f():\n    from augbot.cli import main\n    return main\n")
    assert "augbot.cli" in imports_of(hidden)


def test_the_simulator_imports_no_source_and_no_estimator() -> None:
    files = sorted((PACKAGE / "sim").glob("*.py"))
    assert len(files) >= 5
    for path in files:
        wrong = {
            name
            for name in imports_of(path)
            if name.startswith(("augbot.sources", "augbot.estimators"))
        }
        assert not wrong, f"{path.name} imports {sorted(wrong)}"


@pytest.mark.parametrize("layer", ["codecs", "geometry"])
def test_pure_layers_import_no_io(layer: str) -> None:
    """Codecs and geometry: the standard library's pure parts and augbot's records, nothing else."""
    allowed_stdlib = {"__future__", "dataclasses", "json", "math", "re", "collections", "typing"}
    allowed_augbot = ("augbot.messages", "augbot.errors", "augbot.codecs", "augbot.geometry")
    for path in sorted((PACKAGE / layer).glob("*.py")):
        for name in imports_of(path):
            top = name.split(".")[0]
            ok = top in allowed_stdlib or name.startswith(allowed_augbot)
            assert ok or name.startswith(("collections.", "typing.")), f"{path.name}: {name}"


def test_estimators_import_no_runtime_io() -> None:
    """Estimators are plain objects: no asyncio, no bus, no serial, no files."""
    for path in sorted((PACKAGE / "estimators").glob("*.py")):
        names = imports_of(path)
        wrong = {
            n
            for n in names
            if n.split(".")[0] in {"asyncio", "serial", "serial_asyncio", "aiomqtt", "gpiozero"}
            or n.startswith(("augbot.core.bus", "augbot.sources", "augbot.sinks"))
        }
        assert not wrong, f"{path.name} imports {sorted(wrong)}"


def test_every_library_the_package_imports_is_declared() -> None:
    """A module augbot imports comes from a distribution pyproject.toml names (zstandard and lz4
    were imported by the MCAP code without being declared)."""
    import importlib.metadata  # noqa: PLC0415
    import re  # noqa: PLC0415
    import sys  # noqa: PLC0415
    import tomllib  # noqa: PLC0415

    project = tomllib.loads((PACKAGE.parent / "pyproject.toml").read_text())["project"]
    wanted = [*project["dependencies"]]
    for extra in project["optional-dependencies"].values():
        wanted.extend(extra)
    declared = {re.split(r"[<>=\[ ;]", w, maxsplit=1)[0].lower().replace("_", "-") for w in wanted}
    providers = importlib.metadata.packages_distributions()
    missing = {}
    for path in PACKAGE.rglob("*.py"):
        for name in imports_of(path):
            top = name.split(".")[0]
            if top == "augbot" or top in sys.stdlib_module_names:
                continue
            dists = {d.lower().replace("_", "-") for d in providers.get(top, [top])}
            if not dists & declared:
                missing[top] = path.relative_to(PACKAGE.parent).as_posix()
    assert not missing, f"imported but not declared in pyproject.toml: {missing}"


#: Run in a fresh interpreter: the third-party libraries imported once, then each augbot module
#: imported first in a child forked from it (no augbot module loaded before), its failure printed.
FORK_EACH = """
import os, sys, traceback
import asyncio, numpy, pydantic, pymunk, zstandard, lz4.frame  # not augbot's: loaded once
import scipy.optimize, scipy.sparse.linalg, scipy.special

class Warm(pydantic.BaseModel):  # pydantic's own machinery, loaded on a model's first use
    x: tuple[float, float] = (0.0, 0.0)

assert not [m for m in sys.modules if m == "augbot" or m.startswith("augbot.")]
running = {}
for name in sys.argv[1:] + [None, None]:
    if len(running) == 2 or (name is None and running):
        pid, status = os.wait()
        if status:
            print(running[pid] + ": exit status " + str(status), flush=True)
        del running[pid]
    if name is None:
        continue
    pid = os.fork()
    if pid == 0:
        try:
            __import__(name)
        except BaseException:
            print(name + ": " + traceback.format_exc().strip().splitlines()[-1], flush=True)
            os._exit(1)
        os._exit(0)
    running[pid] = name
while running:
    pid, status = os.wait()
    if status:
        print(running.pop(pid) + ": exit status " + str(status), flush=True)
    else:
        running.pop(pid)
"""


def test_every_module_imports_on_its_own() -> None:
    """Each module first in a fresh interpreter: an import cycle shows only in some orders
    (``from augbot.estimators.ekf import Ekf`` alone used to fail through the runtime package).
    A child forked per module from an interpreter that holds no augbot module yet."""
    import subprocess  # noqa: PLC0415
    import sys  # noqa: PLC0415

    names = sorted(
        ".".join(path.relative_to(PACKAGE.parent).with_suffix("").parts).removesuffix(".__init__")
        for path in PACKAGE.rglob("*.py")
        if path.name != "__main__.py"
    )
    assert len(names) > 60
    done = subprocess.run([sys.executable, "-c", FORK_EACH, *names], capture_output=True,
                          text=True, cwd=PACKAGE.parent, check=False, timeout=300)  # fmt: skip
    assert done.returncode == 0, done.stderr
    assert not done.stdout.splitlines(), done.stdout  # each failure, with its error

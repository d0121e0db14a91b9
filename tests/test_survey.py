"""augbot survey: anchor positions from a recording of a tag moving about, in the simulator
(ground truth known) and on the shared trolley dataset (its anchor table known)."""

from __future__ import annotations

import contextlib
import io
import json
import math
import random
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from augbot.analysis.evaluation import Track, load
from augbot.analysis.survey import rigid_alignment
from augbot.cli import main
from augbot.config import Config, load_config
from augbot.estimators.least_squares import LeastSquares
from augbot.messages import AnchorRange, Point, UwbFrame
from tests.conftest import CONFIGS, copy_recording, only_estimators

ROOM = CONFIGS / "sim_room.toml"
#: The trolley dataset's ranges, whole, without its motion capture (see its README).
RANGES_ONLY = Path(__file__).resolve().parent / "data" / "lias_planar_uwb"
NOISY = "sim.uwb.noise_std=0.1"


def simulate(path: Path, seed: int) -> None:
    """A run to survey: the survey reads its ranges and control-point passes, no estimate, so the
    estimators but least squares (the EKFs above all: most of a run's time) are left out."""
    argv = ["run", "--mode", "sim", "--config", str(ROOM), "--speed", "max", "--seed", str(seed),
            "--set", NOISY, *only_estimators("least_squares"),
            "--no-progress", "--record", str(path)]  # fmt: skip
    assert main(argv) == 0


def rough_guesses(config: Config, path: Path, metres: float, seed: int = 5) -> Path:
    """A config fragment with every anchor up to ``metres`` off in x and y (a floor plan)."""
    rng = random.Random(seed)
    lines = []
    for a in config.anchors:
        x, y, z = a.position
        x, y = x + rng.uniform(-metres, metres), y + rng.uniform(-metres, metres)
        lines += ["[[anchors]]", f'id = "{a.id}"', f"position = [{x:.3f}, {y:.3f}, {z}]", ""]
    path.write_text("\n".join(lines))
    return path


def surveyed(argv: list[str]) -> dict[str, Any]:
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        assert main(["survey", *argv, "--json"]) == 0
    result: dict[str, Any] = json.loads(out.getvalue())
    return result


@pytest.fixture(scope="module")
def laps(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    """Two 5-lap runs of the room, range noise σ = 0.1 m, seeds 1 and 2."""
    folder = tmp_path_factory.mktemp("survey")
    first, second = folder / "seed1.mcap", folder / "seed2.mcap"
    simulate(first, 1)
    simulate(second, 2)
    return first, second


@pytest.mark.parametrize("seed", [1, 2])
def test_five_laps_put_every_anchor_within_10_cm_inside_3_sigma(
    laps: tuple[Path, Path], tmp_path: Path, seed: int
) -> None:
    """From first guesses up to a metre off, the frame fixed by the control points passed. A3,
    in the corner behind the west table, is blocked for 63% of the loop: before the NLoS delays
    were modelled along the path (one-sided reweighting of each range alone) it came out
    0.081 m off on seed 1 and 0.130 m on seed 2 (0.218 m on seed 3); now 0.032 and 0.065 m."""
    config = load_config(ROOM, [NOISY])
    guesses = rough_guesses(config, tmp_path / "plan.toml", 1.0)
    out = tmp_path / "anchors.toml"
    result = surveyed([str(laps[seed - 1]), "--config", str(guesses), "--frame",
                       "control_points", "--out", str(out)])  # fmt: skip
    truth = {a.id: a.position for a in config.anchors}
    assert set(result["anchors"]) == set(truth)
    for anchor, found in result["anchors"].items():
        (x, y, _), (sx, sy) = found["position"], found["std_m"]
        error = math.hypot(x - truth[anchor][0], y - truth[anchor][1])
        assert error <= 0.10, anchor
        assert error <= 3 * math.hypot(sx, sy), anchor
    # seed 2's halves put A0 5 cm apart: its deviation says so, and it is named as poor
    assert all("poorly determined" in w for w in result["warnings"])
    assert result["warnings"] == [] or seed == 2
    # the fragment it wrote is a config the anchors can be taken from
    fragment = load_config([ROOM, out])
    written = [(a.id, *a.position[:2]) for a in fragment.anchors]
    for (anchor, x, y), (name, found) in zip(written, result["anchors"].items(), strict=True):
        assert anchor == name and (x, y) == pytest.approx(found["position"][:2], abs=1e-4)


def survey_from_a_plan(recording: Path, folder: Path, *flags: str) -> dict[str, Any]:
    """``augbot survey`` of a simulated room from first guesses up to a metre off."""
    guesses = rough_guesses(load_config(ROOM, [NOISY]), folder / "plan.toml", 1.0)
    return surveyed([str(recording), "--config", str(guesses), *flags,
                     "--out", str(folder / "a.toml")])  # fmt: skip


def least_squares_rmse(path: Path, anchors: dict[str, tuple[float, float, float]]) -> float:
    """Least squares over a recording's frames with the anchors at ``anchors``, scored
    against its ground truth."""
    data = load(path)
    assert data.config is not None
    solver = LeastSquares.from_config(data.config)
    estimates = []
    for frame in data.frames["tag0"]:
        ranges = tuple(
            AnchorRange(r.anchor_id, Point(*anchors[r.anchor_id]), r.range_m, r.quality)
            for r in frame.ranges
        )
        estimates += solver.update(UwbFrame(frame.stamp_ns, frame.tag_id, ranges))
    errors = Track(data.truth["tag0"]).errors(estimates)
    return float(np.sqrt(np.mean(errors**2)))


def test_least_squares_with_surveyed_anchors_is_within_10_percent_on_another_seed(
    laps: tuple[Path, Path], tmp_path: Path
) -> None:
    config = load_config(ROOM, [NOISY])
    result = survey_from_a_plan(laps[0], tmp_path, "--frame", "control_points")
    found = {a: tuple(f["position"]) for a, f in result["anchors"].items()}
    true = {a.id: a.position for a in config.anchors}
    with_true, with_surveyed = least_squares_rmse(laps[1], true), least_squares_rmse(laps[1], found)
    assert with_surveyed <= 1.1 * with_true, (with_surveyed, with_true)


def test_three_anchors_fix_the_frame_and_the_relations_come_out_right(
    laps: tuple[Path, Path], tmp_path: Path
) -> None:
    """A1 at the origin, A0 on +x, A2 in the +y half-plane; no control point used."""
    config = load_config(ROOM, [NOISY])
    result = survey_from_a_plan(laps[0], tmp_path, "--frame-anchors", "A1,A0,A2")
    anchors = {a: tuple(f["position"]) for a, f in result["anchors"].items()}
    assert anchors["A1"][:2] == (0.0, 0.0) and anchors["A0"][1] == 0.0 and anchors["A2"][1] > 0
    errors = rigid_alignment(anchors, {a.id: a.position for a in config.anchors})
    assert max(errors.values()) <= 0.10, errors


def test_an_anchor_moved_halfway_is_named(laps: tuple[Path, Path], tmp_path: Path) -> None:
    """A2 is 0.5 m further east for the second half of the run: its ranges then are those of
    the moved anchor (with the same noise), the recording's layout unchanged."""
    data = load(laps[0])
    truth = {g.stamp_ns: g for g in data.truth["tag0"]}
    frames = data.frames["tag0"]
    half = frames[len(frames) // 2].stamp_ns
    height = load_config(ROOM).tag.height_m

    def moved(topic: str, message: Any) -> Any:
        if topic != "/uwb" or message.stamp_ns < half:
            return message
        g = truth[message.stamp_ns]
        ranges = []
        for r in message.ranges:
            a = r.position
            before = math.dist((a.x, a.y, a.z), (g.x, g.y, height))
            after = math.dist((a.x + 0.5, a.y, a.z), (g.x, g.y, height))
            shift = after - before if r.anchor_id == "A2" else 0.0
            ranges.append(AnchorRange(r.anchor_id, a, r.range_m + shift, r.quality))
        return UwbFrame(message.stamp_ns, message.tag_id, tuple(ranges), message.firmware)

    shifted = tmp_path / "moved.mcap"
    copy_recording(laps[0], shifted, moved)
    result = surveyed(
        [str(shifted), "--frame", "control_points", "--out", str(tmp_path / "a.toml")]
    )
    named = [w for w in result["warnings"] if "inconsistent" in w]
    assert len(named) == 1 and named[0].startswith("A2 is inconsistent"), result["warnings"]


@pytest.mark.timeout(300)  # 40-55 s beside the rest of the suite on 2 cores
def test_the_trolley_s_anchors_within_15_cm_of_the_dataset_s_table(tmp_path: Path) -> None:
    """No ground truth used (there is none in the data): the frame fixed by three anchors'
    relations, each link's range bias solved for; compared after the best rigid alignment with
    the dataset's anchor table."""
    spec = (CONFIGS / "import" / "lias_planar.toml").read_text()
    head, rest = spec.split("[ground_truth]", 1)
    ranges_only = tmp_path / "ranges_only.toml"
    ranges_only.write_text(head + "[config.tag]" + rest.split("[config.tag]", 1)[1])
    recording = tmp_path / "lias.mcap"
    assert main(["import-csv", str(ranges_only), "--data", str(RANGES_ONLY),
                 "--out", str(recording)]) == 0  # fmt: skip
    data = load(recording)  # once: it is 155,000 messages
    assert not data.truth
    assert data.config is not None
    table = {a.id: a.position for a in data.config.anchors}
    # first guesses half a metre off: no survey needs the table it is scored against
    guesses = rough_guesses(data.config, tmp_path / "plan.toml", 0.5)
    result = surveyed([str(recording), "--config", str(guesses), "--frame-anchors", "a1,a0,a5",
                       "--biases", "--out", str(tmp_path / "a.toml")])  # fmt: skip
    anchors = {a: tuple(f["position"]) for a, f in result["anchors"].items()}
    errors = rigid_alignment(anchors, table)
    assert max(errors.values()) <= 0.15, errors
    # the links' biases come out as the dataset says: between about +0.09 and +0.32 m
    biases = [b for tag in result["link_bias_m"].values() for b in tag.values()]
    assert len(biases) == 24 and 0.0 < np.median(biases) < 0.35


def test_what_a_survey_cannot_do_is_one_line_and_exit_2(
    laps: tuple[Path, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """An anchor with no height or guess (neither in the config nor in the recording's layout),
    a wrong frame anchor, no control point passes."""
    only_a0 = tmp_path / "only_a0.toml"
    only_a0.write_text('[[anchors]]\nid = "A0"\nposition = [1.0, 0.0, 2.0]\n')
    no_layout = tmp_path / "no_layout.mcap"
    copy_recording(laps[0], no_layout, lambda topic, m: None if topic == "/anchor_config" else m)
    out = str(tmp_path / "a.toml")
    cases = [
        ([str(no_layout), "--config", str(only_a0)],
         "no height or first guess for anchor(s) A1, A2, A3, A4"),
        ([str(laps[0]), "--frame-anchors", "A0,A0,A9"],
         "three different anchors of A0, A1, A2, A3, A4"),
    ]  # fmt: skip
    for argv, said in cases:
        assert main(["survey", *argv, "--out", out]) == 2
        err = capsys.readouterr().err
        assert said in err and "Traceback" not in err
    no_passes = tmp_path / "no_passes.mcap"
    copy_recording(laps[0], no_passes, lambda topic, m: None if topic == "/sync_point" else m)
    assert main(["survey", str(no_passes), "--frame", "control_points", "--out", out]) == 2
    assert "0 control point pass(es)" in capsys.readouterr().err


def test_the_survey_s_jacobian_is_its_residuals_derivative(laps: tuple[Path, Path]) -> None:
    """The solver is given the residuals' Jacobian, written out (a finite-difference one was most
    of a survey's time): every block of it (anchors, biases, the tag's path and its prior, the
    control points) equals the residuals' central difference, at the first guesses and away."""
    from augbot.analysis import survey as s  # noqa: PLC0415 - its private parts, on purpose

    data = load(laps[0])
    assert data.config is not None
    ids = [a.id for a in data.config.anchors]
    guesses = {a.id: a.position for a in data.config.anchors}
    options = s._Options(guesses, "control_points", None, 0.1, True)
    problem, init = s._problem(data, data.config, ids, options)
    assert len(problem.triples) and len(problem.c_epoch) and problem.biases  # every block
    rng = np.random.default_rng(3)
    n = len(init)
    # every anchor and bias column, and epochs' columns at the start, middle and end
    columns = [*range(problem.base), *rng.choice(np.arange(problem.base, n), 60, replace=False)]
    for p in (init, init + rng.normal(0.0, 0.3, n)):
        jacobian = problem.jacobian(p).tocsc()
        assert jacobian.shape == (len(problem.residuals(p)), n)
        pattern = problem.sparsity().tocsc() != 0
        assert jacobian.multiply(pattern).nnz == jacobian.nnz  # only where it may be non-zero
        h = 1e-6
        for j in columns:
            step = np.zeros(n)
            step[j] = h
            central = (problem.residuals(p + step) - problem.residuals(p - step)) / (2 * h)
            column = jacobian[:, [j]].toarray().ravel()
            np.testing.assert_allclose(column, central, rtol=1e-5, atol=1e-5)

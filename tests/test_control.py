"""The line-follow PID and the reflectance arithmetic shared by robot and simulator."""

from __future__ import annotations

import pytest

from augbot.drive.control import STOP, LineFollowPid, MotorPower, all_dark, line_position


@pytest.mark.parametrize(
    ("values", "expected"),
    [
        ([0, 0, 1000, 0, 0], 2000),
        ([1000, 0, 0, 0, 0], 0),
        ([0, 0, 0, 0, 1000], 4000),
        ([0, 0, 500, 500, 0], 2500),
        ([0, 300, 900, 300, 0], 2000),
        ([40, 40, 1000, 40, 40], 2000),  # below the noise floor: ignored
    ],
)
def test_line_position_is_the_weighted_mean(values: list[float], expected: float) -> None:
    assert line_position(values, 2000) == pytest.approx(expected)


def test_a_lost_line_reads_as_the_side_it_was_last_seen() -> None:
    white = [10, 20, 30, 20, 10]
    assert line_position(white, 500) == 0
    assert line_position(white, 3900) == 4000


def test_all_dark_means_lifted() -> None:
    assert all_dark([950, 960, 990, 1000, 901])
    assert not all_dark([950, 960, 990, 1000, 899])


def test_pid_steers_towards_the_line_and_saturates_at_max_power() -> None:
    pid = LineFollowPid(kp=0.6, ki=0.00005, kd=0.0, max_power=35)
    assert pid.update([0, 0, 1000, 0, 0]) == MotorPower(35, 35)
    # line under the right sensors: slow the right wheel, turning right
    right = pid.update([0, 0, 0, 500, 500])
    assert right.left == 35 and right.right == pytest.approx(0.0)  # 0.6 * 1500 saturates
    pid.reset()
    # line slightly left of centre: a proportional slowdown of the left wheel
    small = pid.update([0, 0, 1000, 0, 0])
    assert small == MotorPower(35, 35)
    left = pid.update([0, 60, 1000, 0, 0])  # position 1943.4, just left of centre
    assert left.right == 35
    error = 2000 - (60_000 + 2_000_000) / 1060
    assert left.left == pytest.approx(35 - (0.6 + 0.00005) * error)
    assert 0 < left.left < 35


def test_pid_terms() -> None:
    pid = LineFollowPid(kp=0.001, ki=0.0001, kd=0.01, max_power=50)
    first = pid.update([0, 0, 500, 500, 0])  # error +500
    # difference = 0.001*500 + 0.0001*500 + 0.01*500 = 5.55
    assert first == MotorPower(50, pytest.approx(50 - 5.55))
    second = pid.update([0, 0, 500, 500, 0])  # same error: no derivative, integral 1000
    assert second.right == pytest.approx(50 - (0.5 + 0.1))


def test_pid_stops_when_lifted() -> None:
    pid = LineFollowPid(kp=0.6, ki=0.0, kd=0.0, max_power=35)
    assert pid.update([1000] * 5) == STOP
    with pytest.raises(ValueError, match="expected 5"):
        pid.update([0, 0, 0])

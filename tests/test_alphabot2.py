"""The AlphaBot2 drive on gpiozero's MockFactory: pins asserted, the way gpiozero tests itself."""

from __future__ import annotations

import asyncio
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from gpiozero.pins.mock import MockFactory, MockPWMPin

from augbot import runtime
from augbot.config import load_config
from augbot.drive.alphabot2 import AlphaBot2, Pins
from augbot.drive.control import MotorPower
from augbot.sinks.line_follow import LineFollower
from augbot.sources.control_points import ControlPointSource
from tests.devices import FakeDwm1001, FakeMicrobit
from tests.test_mqtt import until

PINS = Pins()


class Tlc1543:
    """A simulated TLC1543: shifts out the last conversion while it clocks in the next address."""

    def __init__(self, factory: MockFactory) -> None:
        self.values = [0] * 11
        self.factory = factory
        self._address = 0
        self._bit = 0
        self._result = 0

    def pin(self, number: int) -> Any:
        return self.factory.pin(number)

    def select(self, low: bool) -> None:
        if low:  # a new cycle: present the previous conversion's MSB
            self._bit = 0
            self._address = 0
            self._present()
        else:  # end of cycle: convert the channel just addressed
            self._result = self.values[self._address]

    def clock(self) -> None:
        if self._bit < 4:
            self._address = (self._address << 1) | int(self.pin(PINS.adc_address).state)
        self._bit += 1
        self._present()

    def _present(self) -> None:
        data = self.pin(PINS.adc_data)
        if self._bit < 10 and (self._result >> (9 - self._bit)) & 1:
            data.drive_high()
        else:
            data.drive_low()


def chip_pin(callback_name: str) -> type[MockPWMPin]:
    class Pin(MockPWMPin):
        chip: Tlc1543 | None = None

        def _change_state(self, value: Any) -> bool:
            changed = super()._change_state(value)
            chip = type(self).chip
            if changed and chip is not None:
                if callback_name == "clock" and value:
                    chip.clock()
                elif callback_name == "select":
                    chip.select(not value)
            return changed

    return Pin


@pytest.fixture
def factory() -> Iterator[tuple[MockFactory, Tlc1543]]:
    mock = MockFactory(pin_class=MockPWMPin)
    chip = Tlc1543(mock)
    clock_pin, select_pin = chip_pin("clock"), chip_pin("select")
    clock_pin.chip = select_pin.chip = chip
    mock.pin(PINS.adc_clock, pin_class=clock_pin)
    mock.pin(PINS.adc_cs, pin_class=select_pin)
    yield mock, chip
    mock.reset()


def motor_state(mock: MockFactory) -> tuple[float, float, bool, bool]:
    pin = mock.pin
    return (
        pin(PINS.ena).state,
        pin(PINS.enb).state,
        bool(pin(PINS.ain1).state),
        bool(pin(PINS.ain2).state),
    )


def config(*extra: str) -> Any:
    return load_config(None, ["drive.calibrate=false", "drive.wait_for_button=false", *extra])


def test_the_adc_reads_each_sensor_through_the_tlc1543(
    factory: tuple[MockFactory, Tlc1543],
) -> None:
    mock, chip = factory
    chip.values[:5] = [17, 1023, 512, 0, 700]
    with AlphaBot2(pin_factory=mock) as robot:
        assert robot.line.read_raw() == [17, 1023, 512, 0, 700]
        chip.values[:5] = [1, 2, 3, 4, 5]
        assert robot.line.read_raw() == [1, 2, 3, 4, 5]


def test_motor_power_becomes_direction_and_pwm(factory: tuple[MockFactory, Tlc1543]) -> None:
    mock, _ = factory
    with AlphaBot2(pin_factory=mock) as robot:
        robot.motors.set(MotorPower(35, 20))
        assert motor_state(mock) == (pytest.approx(0.35), pytest.approx(0.20), False, True)
        assert (bool(mock.pin(PINS.bin1).state), bool(mock.pin(PINS.bin2).state)) == (False, True)
        robot.motors.set(MotorPower(-50, 0))
        assert mock.pin(PINS.ena).state == pytest.approx(0.5)
        assert (bool(mock.pin(PINS.ain1).state), bool(mock.pin(PINS.ain2).state)) == (True, False)
        assert mock.pin(PINS.ena).frequency == 500
    # closing leaves every motor pin low
    assert mock.pin(PINS.ena).state == 0 and mock.pin(PINS.enb).state == 0


def run_follower(follower: LineFollower, loops: int) -> None:
    async def scenario() -> None:
        task = asyncio.create_task(follower.run())
        while follower.loops < loops:  # noqa: ASYNC110 - polling a counter, not an event
            await asyncio.sleep(0.001)
        task.cancel()
        with pytest.raises(asyncio.CancelledError):
            await task

    asyncio.run(scenario())


@pytest.mark.parametrize(
    ("values", "left", "right"),
    [
        ([0, 0, 1000, 0, 0], 0.35, 0.35),  # centred: straight on at max power
        ([0, 0, 0, 1000, 1000], 0.35, 0.0),  # line under the right sensors: turn right
        ([1000, 1000, 0, 0, 0], 0.0, 0.35),  # under the left ones: turn left
    ],
)
def test_given_line_readings_the_motors_get_the_pid_power(
    factory: tuple[MockFactory, Tlc1543], values: list[int], left: float, right: float
) -> None:
    mock, chip = factory
    chip.values[:5] = [round(v * 1023 / 1000) for v in values]
    with AlphaBot2(pin_factory=mock) as robot:
        follower = LineFollower(config().drive, robot)
        pwm = []
        original = robot.motors.set

        def spy(power: MotorPower) -> None:
            original(power)
            pwm.append((mock.pin(PINS.ena).state, mock.pin(PINS.enb).state))

        robot.motors.set = spy  # type: ignore[method-assign]
        run_follower(follower, 3)
        assert pwm[0] == (pytest.approx(left, abs=1e-3), pytest.approx(right, abs=1e-3))
    assert motor_state(mock)[:2] == (0, 0)  # stopped when the drive ended


def test_every_sensor_dark_stops_the_motors(factory: tuple[MockFactory, Tlc1543]) -> None:
    mock, chip = factory
    chip.values[:5] = [1000] * 5  # lifted: no reflection anywhere
    with AlphaBot2(pin_factory=mock) as robot:
        robot.motors.set(MotorPower(35, 35))
        follower = LineFollower(config().drive, robot)
        seen = []
        original = robot.motors.set

        def spy(power: MotorPower) -> None:
            original(power)
            seen.append(mock.pin(PINS.ena).state)

        robot.motors.set = spy  # type: ignore[method-assign]
        run_follower(follower, 2)
        assert seen[0] == 0


class FakeTime:
    def __init__(self) -> None:
        self.now = 0.0

    def clock(self) -> float:
        return self.now

    async def sleep(self, seconds: float) -> None:
        self.now += seconds
        await asyncio.sleep(0)


def test_the_watchdog_stops_the_motors_when_readings_stop(
    factory: tuple[MockFactory, Tlc1543],
) -> None:
    mock, _ = factory
    fake = FakeTime()
    with AlphaBot2(pin_factory=mock) as robot:
        follower = LineFollower(
            config("drive.watchdog_ms=200").drive, robot, clock=fake.clock, sleep=fake.sleep
        )

        async def scenario() -> list[float]:
            robot.motors.set(MotorPower(35, 35))
            follower._last_reading = fake.now  # the last reading, now; none follow
            watchdog = asyncio.create_task(follower._watchdog())
            states = []
            for _ in range(8):  # 8 watchdog periods of 50 ms
                await asyncio.sleep(0)
                states.append(mock.pin(PINS.ena).state)
            watchdog.cancel()
            return states

        states = asyncio.run(scenario())
        assert states[0] == pytest.approx(0.35)  # 50 ms: fine
        assert states[-1] == 0  # after 200 ms without a reading: stopped
        assert follower.watchdog_stops == 1


def test_calibration_turns_on_the_spot_and_learns_min_max(
    factory: tuple[MockFactory, Tlc1543],
) -> None:
    mock, chip = factory
    fake = FakeTime()
    with AlphaBot2(pin_factory=mock) as robot:
        settings = config("drive.calibrate=true", "drive.calibration_s=0.4").drive
        follower = LineFollower(settings, robot, clock=fake.clock, sleep=fake.sleep)
        readings = iter([[100 + 10 * k] * 5 for k in range(200)])
        original = robot.line.read_raw
        robot.line.read_raw = lambda: next(readings)  # type: ignore[method-assign]
        asyncio.run(follower.calibrate())
        assert robot.line.minimum == [100] * 5
        assert robot.line.maximum[0] > 300
        assert robot.line.calibrated
        robot.line.read_raw = original  # type: ignore[method-assign]
        chip.values[:5] = [100, robot.line.maximum[1], 100, 100, 100]
        assert robot.line.read() == [0.0, 1000.0, 0.0, 0.0, 0.0]
        # it turned both ways on the spot: right (left wheel forward), then left
        directions = {bool(s.state) for s in mock.pin(PINS.ain2).states}
        assert directions == {True, False}
    assert motor_state(mock)[:2] == (0, 0)


def test_a_control_point_is_reported_once_with_a_beep(factory: tuple[MockFactory, Tlc1543]) -> None:
    """The hold-off is judged on the source's clock, which the test sets (it used to be wall
    time, and a loaded machine stretched the test's sleeps past the hold-off: a second point
    where none was); each step waits for the poller to have looked, not for a fixed time."""
    mock, _ = factory
    now_ns, looks = [0], [0]

    def clock() -> int:  # called once each time the source polls the sensors
        looks[0] += 1
        return now_ns[0]

    with AlphaBot2(pin_factory=mock) as robot:
        settings = load_config(None, ["drive.control_point_holdoff_s=0.2", "drive.beep_s=0.1"])
        source = ControlPointSource(
            settings.drive, robot, points=[c.name for c in settings.control_points], clock=clock
        )

        async def looked(times: int) -> None:
            since = looks[0]
            await until(lambda: looks[0] >= since + times, f"{times} polls")

        async def scenario() -> list[Any]:
            got: list[Any] = []

            async def consume() -> None:
                async for _, sync in source:
                    got.append(sync)

            async with source:
                task = asyncio.create_task(consume())
                mock.pin(PINS.obstacle_left).drive_low()  # a box in front of the left sensor
                await until(lambda: len(got) == 1, "the first point")
                await until(lambda: not robot.buzzer.is_active, "the beep's end", 10.0)
                mock.pin(PINS.obstacle_left).drive_high()
                await looked(2)
                now_ns[0] = 180_000_000  # 0.18 s on: within the hold-off, ignored
                mock.pin(PINS.obstacle_right).drive_low()
                await looked(3)
                mock.pin(PINS.obstacle_right).drive_high()
                await looked(3)
                assert len(got) == 1
                now_ns[0] = 430_000_000  # after it: the next point
                mock.pin(PINS.obstacle_right).drive_low()
                await until(lambda: len(got) == 2, "the second point")
                task.cancel()
            return got

        first, second = asyncio.run(scenario())
        assert (first.index, first.name, first.since_previous_s) == (0, "P1", None)
        assert (second.index, second.name) == (1, "P2")
        assert second.since_previous_s == pytest.approx(0.43)
        states = mock.pin(PINS.buzzer).states
        assert [bool(s.state) for s in states].count(True) == 2
        # the first beep lasted its beep_s (the event loop's timers fire a few ms early at
        # most; late only by the load, which the test no longer depends on). A mock pin's
        # PinState.timestamp is the time since the pin's previous change, not a clock: the
        # state after the beep's start holds how long the beep was on
        first_on = next(k for k, s in enumerate(states) if s.state)
        assert states[first_on + 1].timestamp >= 0.09


def test_robot_mode_stops_the_motors_first_on_sigterm(
    factory: tuple[MockFactory, Tlc1543], tmp_path: Path
) -> None:
    mock, chip = factory
    chip.values[:5] = [0, 0, 1023, 0, 0]

    async def scenario() -> tuple[list[float], int]:
        uwb = FakeDwm1001(tmp_path / "uwb", rate_hz=20)
        imu = FakeMicrobit(tmp_path / "imu", rate_hz=50)
        uwb.plug()
        imu.plug()
        ports = [f"uwb.port='{tmp_path / 'uwb'}'", f"imu.port='{tmp_path / 'imu'}'"]
        cfg = load_config(None, ["drive.calibrate=false", "drive.wait_for_button=false", *ports])
        graph = runtime.build_graph(cfg, runtime.Options(mode="robot", pin_factory=mock))
        supervisor = runtime.Supervisor(graph)
        run = asyncio.create_task(supervisor.run())
        while mock.pin(PINS.ena).state == 0:  # noqa: ASYNC110 - polling a pin
            await asyncio.sleep(0.01)
        driving = mock.pin(PINS.ena).state
        supervisor.request_stop("SIGTERM")  # what the signal handler does
        states = []
        for _ in range(10):  # within a few turns of the event loop: long before 50 ms
            await asyncio.sleep(0)
            states.append(mock.pin(PINS.ena).state)
        code = await run
        uwb.stop()
        imu.stop()
        return [driving, *states], code

    states, code = asyncio.run(scenario())
    assert states[0] == pytest.approx(0.35)
    assert states[-1] == 0
    assert code == 0
    assert mock.pin(PINS.ena).state == 0 and mock.pin(PINS.enb).state == 0

"""The AlphaBot2-Pi's hardware through gpiozero, pins injected (``pin_factory``).

BCM pins, as wired on the AlphaBot2: motors AIN1 12, AIN2 13, ENA 6 (left) and BIN1 20, BIN2 21,
ENB 26 (right), PWM on the enable pins; the 5-channel IR reflectance array behind a TLC1543 ADC
(CS 5, clock 25, address 24, data out 23); IR obstacle sensors right 16 and left 19 (low when
something is in front); buzzer 4; joystick button 7. Tests pass gpiozero's ``MockFactory``;
gpiozero is imported only here, so simulation never needs it.
"""

from __future__ import annotations

import importlib
import warnings
from dataclasses import dataclass
from types import TracebackType
from typing import TYPE_CHECKING, Any, Self

from augbot.drive.control import SENSORS, MotorPower
from augbot.errors import DeviceError

if TYPE_CHECKING:
    from augbot.core.parts import RunContext

MOTOR_PWM_HZ = 500


@dataclass(frozen=True, slots=True)
class Pins:
    """BCM pin numbers."""

    ain1: int = 12
    ain2: int = 13
    ena: int = 6
    bin1: int = 20
    bin2: int = 21
    enb: int = 26
    adc_cs: int = 5
    adc_clock: int = 25
    adc_address: int = 24
    adc_data: int = 23
    obstacle_right: int = 16
    obstacle_left: int = 19
    buzzer: int = 4
    button: int = 7


def _gpiozero() -> Any:
    try:
        return importlib.import_module("gpiozero")
    except ImportError as exc:
        raise DeviceError("the AlphaBot2 drive needs gpiozero: pip install augbot") from exc


class Motors:
    """The two motors: direction on IN1/IN2, speed as PWM duty on the enable pin."""

    def __init__(self, pins: Pins, pin_factory: Any = None) -> None:
        gz = _gpiozero()
        make = {"pin_factory": pin_factory}
        self._left = (
            gz.DigitalOutputDevice(pins.ain1, **make),
            gz.DigitalOutputDevice(pins.ain2, **make),
            gz.PWMOutputDevice(pins.ena, frequency=MOTOR_PWM_HZ, **make),
        )
        self._right = (
            gz.DigitalOutputDevice(pins.bin1, **make),
            gz.DigitalOutputDevice(pins.bin2, **make),
            gz.PWMOutputDevice(pins.enb, frequency=MOTOR_PWM_HZ, **make),
        )
        self.power = MotorPower(0.0, 0.0)

    @staticmethod
    def _drive(motor: tuple[Any, Any, Any], power: float) -> None:
        in1, in2, enable = motor
        power = max(-100.0, min(100.0, power))
        if power >= 0:  # forward: IN1 low, IN2 high
            in1.off()
            in2.on()
        else:
            in1.on()
            in2.off()
        enable.value = abs(power) / 100.0

    def set(self, power: MotorPower) -> None:
        """Left and right power, -100..100."""
        self._drive(self._left, power.left)
        self._drive(self._right, power.right)
        self.power = power

    def stop(self) -> None:
        """Both motors off (duty 0, direction pins low)."""
        for in1, in2, enable in (self._left, self._right):
            enable.value = 0.0
            in1.off()
            in2.off()
        self.power = MotorPower(0.0, 0.0)

    def close(self) -> None:
        """Stop, then release the pins. Idempotent."""
        if not self._left[2].closed:
            self.stop()
        for device in (*self._left, *self._right):
            device.close()


class ReflectanceArray:
    """The five downward IR sensors through the TLC1543 10-bit ADC, with min/max calibration."""

    def __init__(self, pins: Pins, pin_factory: Any = None) -> None:
        gz = _gpiozero()
        make = {"pin_factory": pin_factory}
        self._cs = gz.DigitalOutputDevice(pins.adc_cs, initial_value=True, **make)
        self._clock = gz.DigitalOutputDevice(pins.adc_clock, **make)
        self._address = gz.DigitalOutputDevice(pins.adc_address, **make)
        self._data = gz.DigitalInputDevice(pins.adc_data, pull_up=None, active_state=True, **make)
        self.minimum = [1023] * SENSORS
        self.maximum = [0] * SENSORS

    def read_raw(self) -> list[int]:
        """One 0..1023 reading per sensor.

        The TLC1543 shifts out the previous conversion while it is told the next address, so
        channels 0..5 are addressed in turn and the first result is dropped.
        """
        values = []
        for channel in range(SENSORS + 1):
            self._cs.off()
            value = 0
            for bit in range(10):
                if bit < 4:  # the 4-bit address of the next conversion, MSB first
                    self._address.value = (channel >> (3 - bit)) & 1
                value = (value << 1) | int(self._data.value)
                self._clock.on()
                self._clock.off()
            self._cs.on()
            values.append(value)
        return values[1:]

    def calibrate_step(self) -> None:
        """Widen the min/max from one reading (called while the robot turns on the spot)."""
        for i, value in enumerate(self.read_raw()):
            self.minimum[i] = min(self.minimum[i], value)
            self.maximum[i] = max(self.maximum[i], value)

    @property
    def calibrated(self) -> bool:
        """True once every sensor has seen some contrast."""
        return all(hi - lo > 50 for lo, hi in zip(self.minimum, self.maximum, strict=True))

    def read(self) -> list[float]:
        """Calibrated readings, 0 (white) .. 1000 (black); raw ×1000/1023 before calibration."""
        raw = self.read_raw()
        if not self.calibrated:
            return [v * 1000 / 1023 for v in raw]
        out = []
        for value, lo, hi in zip(raw, self.minimum, self.maximum, strict=True):
            scaled = (value - lo) * 1000 / (hi - lo)
            out.append(min(1000.0, max(0.0, scaled)))
        return out

    def close(self) -> None:
        """Release the pins. Idempotent."""
        for device in (self._cs, self._clock, self._address, self._data):
            device.close()


def _default_factory(gz: Any) -> Any:
    """gpiozero's own choice of pin library, or a clear error when this is not a Pi."""
    with warnings.catch_warnings():
        # gpiozero warns for every pin library it tries and cannot load; the error says it all
        warnings.simplefilter("ignore", gz.PinFactoryFallback)
        try:
            return gz.Device._default_pin_factory()
        except Exception as exc:
            raise DeviceError(
                f"no GPIO here ({exc}): the AlphaBot2 drive runs on the robot's Raspberry Pi "
                "(with python3-lgpio); elsewhere run the sensors alone: --set drive.enabled=false"
            ) from exc


class AlphaBot2:
    """Every device of the robot; a context manager that leaves the motors off."""

    def __init__(self, pins: Pins | None = None, *, pin_factory: Any = None) -> None:
        pins = pins or Pins()
        gz = _gpiozero()
        if pin_factory is None:
            pin_factory = _default_factory(gz)
        make = {"pin_factory": pin_factory}
        self.motors = Motors(pins, pin_factory)
        self.line = ReflectanceArray(pins, pin_factory)
        self.obstacle_left = gz.DigitalInputDevice(pins.obstacle_left, pull_up=True, **make)
        self.obstacle_right = gz.DigitalInputDevice(pins.obstacle_right, pull_up=True, **make)
        self.buzzer = gz.Buzzer(pins.buzzer, **make)
        self.button = gz.Button(pins.button, pull_up=True, **make)
        self._closed = False

    @property
    def obstacle(self) -> bool:
        """Something in front of either IR obstacle sensor."""
        return bool(self.obstacle_left.is_active or self.obstacle_right.is_active)

    def close(self) -> None:
        """Motors off first, then every pin released. Idempotent."""
        if self._closed:
            return
        self._closed = True
        self.motors.stop()
        self.motors.close()
        self.line.close()
        for device in (self.obstacle_left, self.obstacle_right, self.buzzer, self.button):
            device.close()

    def __enter__(self) -> Self:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()


def robot_of(run: RunContext) -> AlphaBot2:
    """The run's one AlphaBot2, made on first use (its pins from ``run.options.pin_factory``) and
    closed, motors off, after every node has finished."""
    return run.shared(
        "alphabot2", lambda: AlphaBot2(pin_factory=run.options.pin_factory), AlphaBot2.close
    )

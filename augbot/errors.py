"""One error root for everything augbot raises on purpose."""


class AugbotError(Exception):
    """Base of every error augbot raises deliberately."""


class ConfigError(AugbotError, ValueError):
    """A configuration file, an override or a command-line value is wrong."""


class DeviceError(AugbotError, OSError):
    """A serial device, GPIO pin or network peer misbehaved or vanished."""


class RecordingError(AugbotError, ValueError):
    """An MCAP recording cannot be read or written as expected."""


class UnwritableMessageError(RecordingError):
    """One message cannot be written (a stamp out of range): the file itself is intact."""

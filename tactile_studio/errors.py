"""The project's exceptions, one small module that every package may import.

Each error says what was wrong and, where it can, what would be right.
"""


class TactileStudioError(Exception):
    """Base class of every error this package raises on purpose."""


class RigSpecError(TactileStudioError, ValueError):
    """A rig spec (``sim:ball``, ``rig.toml``...) that names nothing we can open."""


class ConfigError(TactileStudioError, ValueError):
    """A configuration value that is out of range or of the wrong type."""


class StageLimitError(TactileStudioError, ValueError):
    """A stage target outside the travel limits, or a non-finite move. Nothing moved."""


class StageAlarmError(TactileStudioError, RuntimeError):
    """The stage is in an alarm or emergency-stop state and needs an explicit unlock."""


class DeviceNotConnectedError(TactileStudioError, ConnectionError):
    """A device that is not (or no longer) connected was used."""


class RecordingError(TactileStudioError, ValueError):
    """A recording, checkpoint or goal file that is missing, truncated or malformed."""


class DeviceProtocolError(DeviceNotConnectedError):
    """A device answered, but not in the protocol we expect (not GRBL, too old, garbage)."""


class DeviceTimeoutError(TactileStudioError, TimeoutError):
    """A device did not answer, or a motion did not finish, within its timeout."""


class StageCommandError(TactileStudioError, RuntimeError):
    """The stage controller refused a command; the message carries its documented reason."""


class ContactLimitError(StageLimitError):
    """The contact guard refused or stopped a downward move: the gel is pressed too hard."""


class DevicePortBusyError(DeviceNotConnectedError):
    """A device's port is held by another program (opened for exclusive use); the message names
    the holder where it can, and how to stop the machine from there."""


class StageInterruptedError(StageAlarmError):
    """A move ended before its target: stop(), the machine's feed hold or a jog cancel, an alarm or
    a reset. The message says where the stage stopped and why; the stage is locked until unlock().

    Attributes:
        position_mm: (x, y, z) where the stage came to rest, mm (None where unknown).
        target_mm: (x, y, z) the move was going to, mm.
        reason: why it stopped, in words.
    """

    def __init__(self, message: str, *, position_mm=None, target_mm=None, reason: str = ""):
        super().__init__(message)
        self.position_mm = None if position_mm is None else tuple(float(v) for v in position_mm)
        self.target_mm = None if target_mm is None else tuple(float(v) for v in target_mm)
        self.reason = reason

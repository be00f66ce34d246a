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

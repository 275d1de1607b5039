"""Exception types raised for invalid input.

Every message is one line that names the offending field and the allowed range, so the command line can
print it as is (no traceback) and notebooks show something readable.
"""


class LFWDError(Exception):
    """Base class of every error lfwd_jax raises on purpose."""


class ParameterError(LFWDError, ValueError):
    """A model or simulation parameter is missing, unknown or out of its allowed range.

    ``field`` is the dotted name of the offending entry (``device.drop_mass``, ``soil.K_p``,
    ``simulation.dt``); ``str(err)`` is ``"<field>: <what is wrong>"``.
    """

    def __init__(self, field: str, message: str):
        self.field = field
        self.message = message
        super().__init__(f"{field}: {message}")


class ScenarioError(ParameterError):
    """A scenario file is missing, unreadable or malformed (bad TOML: the message names the line)."""

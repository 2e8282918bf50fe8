"""Exceptions raised by clvox.

Every error about user input names the input (file, yarn, point index, option) and says what
is wrong with it, so that a message alone is enough to fix the call.
"""


class ClvoxError(Exception):
    """Base class of clvox's own errors."""


class InputError(ClvoxError, ValueError):
    """Bad user input: a scene, a profile, a file or an option. The message names it."""


class DeviceError(ClvoxError, RuntimeError):
    """No usable OpenCL device, or a kernel that failed to build or run."""


class MemoryBudgetError(ClvoxError, MemoryError):
    """A grid or buffer that does not fit the memory budget; the message says how much it needs."""


class OptionError(InputError):
    """A bad value of a named option (a keyword argument of the API, an option of the CLI).

    ``option`` is the keyword (``"radius"``), ``value`` what was given, ``reason`` what is wrong
    with it (with the bound), ``where`` the file it applied to ("" if none). The message reads
    ``FILE: radius=1e+06: REASON``; :meth:`for_command_line` gives ``FILE: --radius 1e+06: REASON``.
    """

    def at(self, where) -> "OptionError":
        """The same error about the file ``where``."""
        return OptionError(self.option, self.value, self.reason, where)

    def __init__(self, option: str, value, reason: str, where="") -> None:
        self.option, self.value, self.reason, self.where = option, value, reason, str(where)
        shown = f"{value:g}" if isinstance(value, float) else repr(value)
        super().__init__(f"{self._prefix()}{option}={shown}: {reason}")

    def _prefix(self) -> str:
        return f"{self.where}: " if self.where else ""

    def for_command_line(self, names: dict) -> str:
        """The message with the option's command-line name (``names``: keyword -> ``--option``)."""
        return f"{self._prefix()}{names.get(self.option, self.option)} {_show(self.value)}: {self.reason}"


def _show(value) -> str:
    return f"{value:g}" if isinstance(value, float) else str(value)

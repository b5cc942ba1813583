"""The errors a user can cause, each a one-line message; the command line maps them to exit codes.

    InputError            bad input of any kind (exit code 1): names the file, packet or key
      FlightError         a flight log or truth file whose content is broken
      ConfigError         a setting, a configuration or calibration file, a simulator option
      OutputError         an output folder that cannot take the run
    UsageError            the command line itself is wrong (exit code 2)

Anything else that escapes is a bug of ours (exit code 3).
"""

MAX_MESSAGE = 400      # characters: a message quoting a huge key or value stays readable


def _one_line(text: str) -> str:
    """Text quoted from a broken file (a field name with a newline byte in it, say) cannot break
    the line: characters that do not print are written as their escapes (``\\n``, ``\\x00``);
    and it cannot fill a screen."""
    if not text.isprintable():
        text = "".join(c if c.isprintable() else repr(c)[1:-1] for c in text)
    if len(text) > MAX_MESSAGE:
        text = text[:MAX_MESSAGE - 20] + " ... (cut)"
    return text


class InputError(ValueError):
    """Bad input: one line naming the file, the packet or key, and the problem."""

    def __init__(self, message: str = "", *args):
        super().__init__(_one_line(str(message)), *args)


class FlightError(InputError):
    """A flight log (or its truth) that cannot be read as it is."""


class ConfigError(InputError):
    """A setting out of range or of the wrong type, an unknown key, an unreadable settings file."""


class OutputError(InputError):
    """The output folder cannot be used (one line naming it and why)."""


class UsageError(Exception):
    """A command line that cannot be run as written (exit code 2)."""

    def __init__(self, message: str = "", *args):
        super().__init__(_one_line(str(message)), *args)

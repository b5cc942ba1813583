"""Errors of bad input: one line naming the file, the packet or key, and the problem."""


class FlightError(ValueError):
    """Bad input: the message is one line naming the file, the packet or key, and the problem.

    Text quoted from a broken file (a field name with a newline byte in it, say) cannot break the
    line: characters that do not print are written as their escapes (``\\n``, ``\\x00``)."""

    def __init__(self, message: str = "", *args):
        text = str(message)
        if not text.isprintable():
            text = "".join(c if c.isprintable() else repr(c)[1:-1] for c in text)
        super().__init__(text, *args)

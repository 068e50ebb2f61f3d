"""The one exception type of the recording tools."""


class RecordError(ValueError):
    """A bad recording path, a file that is not MCAP, a missing episode, a malformed frame.

    The message is one line, fit to print as is (``ldpd.replay`` does).
    """

"""Exceptions that the command line turns into exit statuses.

``InputError`` means the user gave us something we cannot use (a scene, a path,
an option): the CLI prints its message, without a traceback, and exits with 2.
Everything else is a failure of ours or of the machine and exits with 1.
"""

from __future__ import annotations


class DyntexError(Exception):
    """Base class of the errors dyntex-cl raises on purpose (exit status 1)."""

    exit_status = 1


class InputError(DyntexError):
    """Bad input: scene file, image, path or option (exit status 2).

    The message names the file, the key and what is expected.
    """

    exit_status = 2


class DeviceError(DyntexError):
    """No usable OpenCL platform or device, or a kernel that failed to build."""

    exit_status = 1


def did_you_mean(word: str, choices) -> str:
    """Return ``" (did you mean 'x'?)"`` for the closest choice, or ``""``."""
    import difflib

    close = difflib.get_close_matches(word, list(choices), n=1, cutoff=0.6)
    return f" (did you mean '{close[0]}'?)" if close else ""

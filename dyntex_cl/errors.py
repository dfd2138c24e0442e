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


class SceneError(InputError):
    """A scene file's table or value off its rules (exit status 2), as the parser's validators raise it.

    ``path`` is the scene file, ``key`` the key path of the value (``layers[1].skeletons[0].frequency``;
    empty for the file as a whole), ``detail`` what is wrong and expected. The message reads
    ``"PATH: KEY: DETAIL"`` (``"PATH: DETAIL"`` without a key), so nothing needs to parse it for the key.
    """

    def __init__(self, path, key: str, detail: str):
        super().__init__(f"{path}: {key}: {detail}" if key else f"{path}: {detail}")
        self.path, self.key, self.detail = path, key, detail

    def __reduce__(self):                 # pickled whole (a farm's worker, a server's answer)
        return (type(self), (self.path, self.key, self.detail))


class DeviceError(DyntexError):
    """No usable OpenCL platform or device, or a kernel that failed to build."""

    exit_status = 1


def did_you_mean(word: str, choices) -> str:
    """Return ``" (did you mean 'x'?)"`` for the closest choice, or ``""``."""
    import difflib

    close = difflib.get_close_matches(word, list(choices), n=1, cutoff=0.6)
    return f" (did you mean '{close[0]}'?)" if close else ""

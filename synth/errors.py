"""User-facing errors: one line, naming the file and the field, exit code 2."""

from __future__ import annotations


class SynthError(Exception):
    """An error caused by the user's input (spec, asset, path, mesh).

    The message is a single line that names the file and, where it applies, the field.
    The CLI prints it without a traceback and exits with code 2.
    """

    exit_code = 2

    def __init__(self, message: str):
        super().__init__(" ".join(str(message).split()))

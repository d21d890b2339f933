"""Errors that are the user's to fix.

Every exception derived from :class:`GptDriverError` is shown by the CLI as one line, without a
traceback. Anything else is a bug in gptdriver and keeps its traceback.
"""


class GptDriverError(Exception):
    """A problem with the user's input, files or arguments, explained in the message."""


class GptDriverWarning(UserWarning):
    """Something the user should know that does not stop the command; the CLI prints it as one
    ``warning:`` line."""


class FrameError(GptDriverError, ValueError):
    """A Frame failed validation. The message names the frame token and the field."""

    def __init__(self, token: str, field: str, problem: str):
        self.token = token
        self.field = field
        self.problem = problem
        super().__init__(f"frame {token!r}, field {field!r}: {problem}")


class DatasetError(GptDriverError):
    """A dataset directory is missing, corrupt or incomplete."""


def invalid_settings(what: str, exc) -> GptDriverError:
    """A one-line error for a pydantic ``ValidationError`` of ``what``'s settings, naming each field."""
    problems = "; ".join(f"{'.'.join(map(str, e['loc'])) or 'settings'}: {e['msg']}" for e in exc.errors())
    return GptDriverError(f"{what}: bad settings ({problems})")

"""The one way offbench turns an exception, or a recorded error, into one line.

offbench's rule is that bad input and failed cells are reported in one line, never a traceback:
run.json's ``error``, a broken plugin's reason in ``offbench list``, the ``offbench: error:`` line
of the command line, the reasons a results directory leaves a table out. Every one of them is
written by a function of this module.
"""

from __future__ import annotations

__all__ = ["one_line", "user_message", "first_line"]


def first_line(text: object, default: str = "") -> str:
    """The first line of a text, stripped; ``default`` when there is none (empty or None)."""
    lines = str(text or "").strip().splitlines()
    return lines[0] if lines else default


def one_line(exc: BaseException, *, kind: bool = True) -> str:
    """An exception in one line: ``"ValueError: first line of the message"``.

    Args:
        exc: the exception.
        kind: put the exception's type in front (what run.json and broken entries record);
            False gives the first line of the message alone.

    Returns:
        The line; an exception without a message is its type's name.
    """
    line = first_line(exc)
    name = type(exc).__name__
    if not line:
        return name
    return f"{name}: {line}" if kind else line


def user_message(exc: BaseException) -> str:
    """What the command line prints after ``offbench: error:``: the message's first line, with an
    OS error said as its reason and file name (``No such file or directory: grid.toml``)."""
    if isinstance(exc, OSError) and exc.strerror:
        where = f": {exc.filename}" if exc.filename else ""
        return first_line(f"{exc.strerror}{where}", type(exc).__name__)
    return one_line(exc, kind=False)

"""The one-line error formatter every error message of offbench goes through."""

from __future__ import annotations

from offbench.errors import first_line, one_line, user_message


def test_one_line_keeps_the_first_line_and_names_the_type():
    exc = ValueError("  bad budget fraction 1.5\nTraceback (most recent call last): ...")
    assert one_line(exc) == "ValueError: bad budget fraction 1.5"
    assert one_line(exc, kind=False) == "bad budget fraction 1.5"


def test_an_exception_without_a_message_is_its_type():
    assert one_line(RuntimeError()) == "RuntimeError"
    assert one_line(KeyError(), kind=False) == "KeyError"
    assert one_line(ValueError("\n \n")) == "ValueError"


def test_user_message_says_an_os_error_as_its_reason_and_file():
    missing = FileNotFoundError(2, "No such file or directory", "grid.toml")
    assert user_message(missing) == "No such file or directory: grid.toml"
    assert user_message(PermissionError(13, "Permission denied")) == "Permission denied"
    assert user_message(OSError("disk on fire\nmore")) == "disk on fire"
    assert user_message(ValueError("one\ntwo")) == "one"


def test_first_line_of_a_recorded_error():
    assert first_line("RuntimeError: boom\ntrace") == "RuntimeError: boom"
    assert first_line(None, "no error recorded") == "no error recorded"
    assert first_line("  \n", "none") == "none"

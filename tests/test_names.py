"""The tag-name rule (tagmap.names): one check at the edge, escaping on every terminal."""

from __future__ import annotations

import pytest

from tagmap.errors import InputError
from tagmap.names import MAX_TAG_CHARS, normalise_whitespace, printable, tag_name, tag_problem


@pytest.mark.parametrize(
    ("raw", "want"),
    [
        ("chair", "chair"),
        ("  coffee   table ", "coffee table"),
        ("dining\ntable", "dining table"),  # a newline is whitespace: normalised, not refused
        ("night\tstand\r\n", "night stand"),
        ("sofa\u00a0bed", "sofa bed"),  # NBSP
        ("caf\u00e9", "caf\u00e9"),
        ("x" * MAX_TAG_CHARS, "x" * MAX_TAG_CHARS),
    ],
)
def test_whitespace_is_normalised(raw, want):
    assert tag_name(raw, "labels.json") == want
    assert tag_problem(raw) is None


@pytest.mark.parametrize(
    ("raw", "why"),
    [
        ("", "empty"),
        (" \n\t ", "empty"),
        ("red\x1b[31mchair", "U+001B"),
        ("bell\x07", "U+0007"),
        ("abc\u202edcba", "U+202E"),
        ("rtl\u200fmark", "U+200F"),
        ("iso\u2066late", "U+2066"),
        ("del\x7f", "U+007F"),
        ("c1\x85control", None),  # NEL is whitespace in Python: normalised
        ("x" * (MAX_TAG_CHARS + 1), "201 characters"),
        (3, "int"),
    ],
)
def test_bad_names_are_refused_in_one_line_naming_the_file(raw, why):
    if why is None:
        assert tag_name(raw, "f") == "c1 control"
        return
    assert why in tag_problem(raw)
    with pytest.raises(InputError) as err:
        tag_name(raw, "scene/instances.json", "fix the class name")
    message = str(err.value)
    assert message.startswith("scene/instances.json: the tag name ") and message.endswith("fix the class name")
    assert "\n" not in message and "\x1b" not in message and "\u202e" not in message


def test_printable_escapes_every_control_character():
    nasty = "a\x1b]0;title\x07b\rc\u202ed\u2066e\n"
    shown = printable(nasty)
    assert shown == "'a\\x1b]0;title\\x07b\\rc\\u202ed\\u2066e\\n'"
    assert all(ch.isprintable() for ch in shown)
    assert printable("line one\nline two\x1b", keep_newlines=True, quote=False) == "line one\nline two\\x1b"
    assert printable("back\\slash") == "'back\\\\slash'"  # quoted: unambiguous
    assert printable("x" * 50, limit=10, quote=False) == "x" * 7 + "..."
    assert normalise_whitespace(" a \u2028 b ") == "a b"


def test_terminal_streams_escape_everything_but_newline_tab_and_tqdm_redraws(capsys):
    import sys

    from tqdm import tqdm

    from tagmap.names import terminal_text
    from tagmap.terminal import escaped_output

    assert terminal_text("a\x1b[31mb\rc\u202ed\ne\tf\x9b") == "a\\x1b[31mb\\rc\\u202ed\ne\tf\\x9b"
    with escaped_output():
        print("tag \x1b]0;title\x07 \r\u2066x")
        print("\rnot tqdm", file=sys.stderr)
        for _ in tqdm(range(2), file=sys.stderr, desc="bar", mininterval=0):
            pass
    out, err = capsys.readouterr()
    assert out == "tag \\x1b]0;title\\x07 \\r\\u2066x\n"
    assert err.startswith("\\rnot tqdm\n\rbar:") and "\\r" not in err.split("\n", 1)[1]

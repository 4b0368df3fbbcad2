import pytest

from hirobot_common.text import MAX_USER_TEXT_CHARS, UserTextError, clean_user_text


def test_normalizes_whitespace_and_control_characters():
    assert clean_user_text("  that's\tnot \n trash\x07 ") == "that's not trash"


def test_accepts_utf8_bytes_and_non_english_text():
    assert clean_user_text("ce n'est pas une poubelle ☕".encode()) == "ce n'est pas une poubelle ☕"


@pytest.mark.parametrize("raw, why", [
    ("", "empty"),
    ("   \n\t ", "empty"),
    ("\x00\x01", "empty"),
    (b"\xff\xfe not utf8", "not valid UTF-8"),
    ("bad \udcff surrogate", "unpaired surrogates"),
    ("x" * (MAX_USER_TEXT_CHARS + 1), "at most"),
])
def test_rejects_bad_text_with_a_reason(raw, why):
    with pytest.raises(UserTextError, match=why):
        clean_user_text(raw)


def test_one_megabyte_is_refused_not_truncated():
    with pytest.raises(UserTextError, match="1048576 characters"):
        clean_user_text("a" * 2**20)

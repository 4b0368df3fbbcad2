"""Validation of free text coming from users (prompts, interjections).

User text arrives from keyboards, speech recognition and other machines, so it can be empty, huge,
or not even UTF-8. Nodes call :func:`clean_user_text` and answer bad input with a clear message
instead of acting on it or dying.
"""

from __future__ import annotations

MAX_USER_TEXT_CHARS = 2000  # far beyond any spoken sentence; longer input is refused, not truncated


class UserTextError(ValueError):
    """The text cannot be used as a prompt or interjection; str(error) says why, for the user."""


def clean_user_text(raw: str | bytes, max_chars: int = MAX_USER_TEXT_CHARS) -> str:
    """Return ``raw`` as normalized text: UTF-8 decoded, whitespace collapsed.

    Raises UserTextError for empty, non-UTF-8, over-long, or control-character-only input.
    """
    if isinstance(raw, bytes):
        try:
            raw = raw.decode("utf-8")
        except UnicodeDecodeError as exc:
            raise UserTextError(f"text is not valid UTF-8 (bad byte at offset {exc.start})") from None
    try:
        raw.encode("utf-8")
    except UnicodeEncodeError:  # lone surrogates, e.g. from a mis-decoded command line
        raise UserTextError("text is not valid UTF-8 (contains unpaired surrogates)") from None
    if len(raw) > max_chars:
        raise UserTextError(f"text is {len(raw)} characters long; at most {max_chars} are accepted")
    printable = "".join(ch if ch.isprintable() else " " for ch in raw)
    text = " ".join(printable.split())
    if not text:
        raise UserTextError("text is empty")
    return text

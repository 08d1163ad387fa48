"""Text shown to people: on a terminal, in a spreadsheet, on the report page.

Names and paths come from folder names, gallery files and run folders, so they may hold characters that change how
the text around them looks instead of being seen: controls (C0, DEL, C1: a terminal runs ``ESC [ ...`` as a
command), format characters (Unicode Cf: U+202E turns the rest of a line around, U+2066 isolates, zero-width
spaces hide), line and paragraph separators (Zl, Zp) and lone surrogates (an undecodable file-name byte; they cannot
even be written as UTF-8). :func:`displayable` shows each of them as a visible escape.
"""

import unicodedata

# OWASP "CSV injection": a cell starting with one of these (after any leading blanks) is run as a formula
_FORMULA_START = ("=", "+", "-", "@")
# Unicode categories shown escaped: controls, format characters, line / paragraph separators, surrogates
_HIDDEN = frozenset(("Cc", "Cf", "Zl", "Zp", "Cs"))
_NAMED = {"\t": "\\t", "\n": "\\n", "\r": "\\r"}


def _escape(ch: str) -> str:
    code = ord(ch)
    if ch in _NAMED:
        return _NAMED[ch]
    if code < 0x100:
        return f"\\x{code:02x}"
    if code < 0x10000:
        return f"\\u{code:04x}"
    return f"\\U{code:08x}"


def displayable(text, keep: str = "") -> str:
    """``text`` with every control (C0, DEL, C1), format (Cf), line or paragraph separator (Zl, Zp) and lone
    surrogate character written as a visible escape, as Python writes it: ``\\x1b``, ``\\t``, ``\\u202e``,
    ``\\udcff``, ``\\U000e0001``; every other character, backslashes included, stays as it is (so this is for
    reading, not a reversible encoding). Characters in ``keep`` stay too. The result is printable and encodes as
    UTF-8."""
    text = str(text)
    if text.isprintable() and text.isascii():  # the common case, quickly
        return text
    return "".join(
        _escape(ch) if ch not in keep and unicodedata.category(ch) in _HIDDEN else ch for ch in text
    )


def spreadsheet_safe(text: str) -> str:
    """A cell value that spreadsheet programs will not run as a formula: a value starting with =, +, -, @ (after
    any leading blanks), tab or carriage return gets a leading single quote. Every hidden character of
    :func:`displayable` except tab, newline and carriage return (which the CSV writers replace or quote) is
    shown escaped, so a name with U+202E reads the same in the sheet as on the terminal."""
    text = displayable(text, keep="\t\n\r")
    if text[:1] in ("\t", "\r") or text.lstrip().startswith(_FORMULA_START):
        return "'" + text
    return text

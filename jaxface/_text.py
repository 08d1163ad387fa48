"""Text written into CSV files that people open in spreadsheets."""

# OWASP "CSV injection": a cell starting with one of these (after any leading blanks) is run as a formula
_FORMULA_START = ("=", "+", "-", "@")


def spreadsheet_safe(text: str) -> str:
    """A cell value that spreadsheet programs will not run as a formula: a value starting with =, +, -, @ (after
    any leading blanks), tab or carriage return gets a leading single quote."""
    text = str(text)
    if text[:1] in ("\t", "\r") or text.lstrip().startswith(_FORMULA_START):
        return "'" + text
    return text

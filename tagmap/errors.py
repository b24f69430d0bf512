"""Errors users can act on. Each message names the file (or input) and the fix."""


class TagmapError(Exception):
    """Base of every error tagmap reports to a user as one clear line (CLI exit code 2)."""


class InputError(TagmapError):
    """Bad input: a missing, unreadable or inconsistent file. Name the file and the fix."""


class SchemaError(TagmapError):
    """An artifact whose schema is missing columns, has the wrong types, or is too new."""

"""Seeing and sharing maps: the self-contained HTML viewer (``viewer``), top-down pictures and the
evaluation plots (``plotting``, the one plotting module), and exports for other tools (``export``).
``scene`` reads once, from a map directory, what all of them draw. docs/viewer.md."""

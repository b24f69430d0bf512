"""The map directory OUT: what is written into it and how it is checked (docs/architecture.md,
"The map directory package")."""

"""tagmap: text-based 3D tag maps (Zhang et al., CoRL 2024).

The domain library: viewpoints, the tag map and its artifacts, taggers, filters, localization,
the pose graph, evaluation and the LLM tool API. It knows nothing of Luigi; the batch pipeline
(`pipeline`, `tasks/`) only wires these pieces. Conventions: docs/conventions.md.
"""

__version__ = "0.1.0"

"""tagmap: text-based 3D tag maps (Zhang et al., CoRL 2024).

The domain library: viewpoints, the tag map and its artifacts, taggers, filters, localization,
the pose graph, evaluation and the LLM tool API, and the pipeline's stages as plain Python
(`tagmap.stages`, `tagmap.workspace`, `tagmap.driver.build_map`). It knows nothing of Luigi; the
Luigi pipeline (the `pipeline` package) only wires these pieces. Conventions: docs/conventions.md.
"""

__version__ = "0.1.0"

"""How a word reaches a map tag: the resolver (exact, else MiniLM snapping), the shipped MiniLM
embeddings, WordNet tag knowledge and the reverse lexicon, the offline request baseline, tool
argument validation and the per-map cache folders. ``tagmap.tools`` (the map's tools) stands on
this package; ``tagmap.llm`` (the chat loop that calls the tools) stands on both."""

"""Package data of tagmap: the artifacts' JSON schemas; read via tagmap.resources.schemas_dir()."""

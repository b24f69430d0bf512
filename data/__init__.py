"""Package data of tagmap: facts as data (see README.md here); read via tagmap.resources.data_dir()."""

"""Stage ``normals``: front and back normal maps (rendered oracle, from files, or from a network)."""

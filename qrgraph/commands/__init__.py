"""One module per CLI command, each a thin layer over :mod:`qrgraph.api`."""

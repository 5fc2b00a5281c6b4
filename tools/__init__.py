"""Developer tools that are neither benchmarks nor part of the package, each run as
``python -m tools.NAME``: ``tools.compare_outputs`` (before/after output trees) and
``tools.structure`` (the package's import structure)."""

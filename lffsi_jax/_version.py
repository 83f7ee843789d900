"""The package version (one place; imported by the package and by the writers that stamp files)."""

__version__ = "0.1.0"

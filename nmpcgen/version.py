"""The package's version: recorded in every generated artefact and its manifest."""

__version__ = "0.1.0"

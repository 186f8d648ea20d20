"""Leafbot: detect, localize and cut leaves at the stem."""

__version__ = "0.1.0"

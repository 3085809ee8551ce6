"""synih: imagine the wrist camera — novel-view synthesis of the in-hand view for visuomotor policies."""

__version__ = "0.1.0"

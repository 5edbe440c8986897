"""jaxvh: 3-D pose tracking from multi-view silhouettes with visual hull constraints."""

__version__ = "0.1.0"

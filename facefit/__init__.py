"""facefit: anthropometric modeling of faces from range scans."""

__version__ = "0.1.0"

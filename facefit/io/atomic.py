"""Deprecated alias: the one atomic writer is facefit.pipeline.cache (fsync + os.replace).

Kept only until facefit/cleanup.py imports from facefit.pipeline.cache; then delete this file.
"""
from ..pipeline.cache import atomic_path, atomic_write_bytes, atomic_write_text

__all__ = ["atomic_path", "atomic_write_bytes", "atomic_write_text"]

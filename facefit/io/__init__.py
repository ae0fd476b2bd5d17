"""Reading and writing scans, meshes and landmark files; units (mm inside the toolkit).

meshes.py dispatches by extension to one module per format (obj, ply, glb, off, o3d); landmarks.py
reads and writes landmark files; units.py detects units. Writes go through the one atomic writer,
facefit.pipeline.cache."""
from .landmarks import (
    check_landmarks,
    landmarks_from_picks,
    landmarks_to_mm,
    read_landmark_groups,
    read_landmarks,
    write_landmarks,
)
from .meshes import read_mesh, read_scan, write_mesh
from .units import UNIT_SCALE_MM, detect_units

__all__ = [
    "read_scan", "read_mesh", "write_mesh", "read_landmarks", "write_landmarks", "check_landmarks",
    "landmarks_to_mm", "landmarks_from_picks", "read_landmark_groups", "detect_units", "UNIT_SCALE_MM",
]

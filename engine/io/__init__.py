"""Readers for the data facefit consumes: coloured scans with 3D landmarks, iBUG ``.pts`` files."""

from ._scan import Scan, load_scan, read_landmarks3d, list_scans
from ._pts import read_pts, write_pts

__all__ = ["Scan", "load_scan", "read_landmarks3d", "list_scans", "read_pts", "write_pts"]

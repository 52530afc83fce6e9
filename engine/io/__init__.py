"""Readers for the data facefit consumes: coloured scans with 3D landmarks, iBUG ``.pts`` files, images."""

from ._scan import Scan, load_scan, read_landmarks3d, list_scans
from ._pts import read_pts, write_pts
from ._image import FORMATS_TEXT, ImageError, check_complete, load_image, read_image_header, sniff_format
from ._exif import ExifFocal, exif_focal_for_photos, exif_focal_options, read_exif_focal

__all__ = ["check_complete", "Scan", "load_scan", "read_landmarks3d", "list_scans", "read_pts", "write_pts", "load_image", "ImageError",
           "read_image_header", "sniff_format", "FORMATS_TEXT", "read_exif_focal", "exif_focal_options", "exif_focal_for_photos", "ExifFocal"]

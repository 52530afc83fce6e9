"""68-point iBUG landmarks: validation and parsing of given landmarks, automatic detection (dlib).

Coordinates are 0-based pixels everywhere (x right, y down, integer values at pixel centres).
"""

from ._detect import (DETECTOR, FaceDetection, NoFaceError, adopt_prefetch, detect_face, detect_faces, detect_landmarks,
                      discard_prefetches, prefetch_file_child, prefetch_landmarks, prefetch_pending, preload_models)
from ._noise import GROUPS, OUTER_EYE_CORNERS, LandmarkNoise, face_size, fit_student_t, group_scales
from ._validate import N_LANDMARKS, parse_landmarks, validate_landmarks

__all__ = ["DETECTOR", "detect_landmarks", "detect_face", "FaceDetection", "detect_faces", "preload_models", "NoFaceError",
           "validate_landmarks", "parse_landmarks",
           "N_LANDMARKS", "OUTER_EYE_CORNERS", "GROUPS", "LandmarkNoise", "face_size", "fit_student_t",
           "group_scales", "adopt_prefetch", "discard_prefetches", "prefetch_file_child",
           "prefetch_landmarks", "prefetch_pending"]

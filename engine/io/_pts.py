"""iBUG ``.pts`` landmark files (``version: 1``, ``n_points: 68``, ``{ x y ... }``, 1-based pixels)."""

from __future__ import annotations

import os
from typing import IO, Union

import numpy as np

PathOrFile = Union[str, os.PathLike, IO]


def read_pts(file_obj: PathOrFile | bytes, n_points: int | None = 68) -> np.ndarray:
    """Parse a ``.pts`` file into ``(n, 2)`` **0-based** pixel coordinates.

    The iBUG format counts pixels from 1; facefit works in 0-based pixel coordinates whose
    integer values are pixel centres (OpenCV's convention), so 1 is subtracted.

    Raises
    ------
    ValueError
        With a message naming what is wrong (missing braces, wrong count, non-numbers).
    """
    if isinstance(file_obj, bytes):
        text = file_obj.decode("utf-8", errors="replace")
    elif isinstance(file_obj, (str, os.PathLike)):
        with open(file_obj, encoding="utf-8", errors="replace") as fh:
            text = fh.read()
    else:
        data = file_obj.read()
        text = data.decode("utf-8", errors="replace") if isinstance(data, bytes) else data
    if "{" not in text or "}" not in text:
        raise ValueError("a .pts file needs its points between '{' and '}'")
    header, _, rest = text.partition("{")
    body, _, _ = rest.partition("}")
    declared = None
    for line in header.splitlines():
        if line.strip().lower().startswith("n_points"):
            try:
                declared = int(line.split(":", 1)[1])
            except (IndexError, ValueError):
                raise ValueError(f"unreadable n_points line: {line.strip()!r}") from None
    rows = [ln.split() for ln in body.splitlines() if ln.strip()]
    try:
        pts = np.array([[float(r[0]), float(r[1])] for r in rows], dtype=np.float64)
    except (ValueError, IndexError):
        raise ValueError("every .pts line between the braces must be two numbers 'x y'") from None
    pts = pts.reshape(-1, 2)
    if declared is not None and declared != len(pts):
        raise ValueError(f"n_points says {declared} but {len(pts)} points are listed")
    if n_points is not None and len(pts) != n_points:
        raise ValueError(f"expected {n_points} landmarks, got {len(pts)}")
    return pts - 1.0


def write_pts(file_obj: PathOrFile, points: np.ndarray) -> None:
    """Write 0-based ``(n, 2)`` points as an iBUG ``.pts`` file (1-based)."""
    pts = np.asarray(points, np.float64) + 1.0
    lines = ["version: 1", f"n_points: {len(pts)}", "{"]
    lines += [f"{x:.3f} {y:.3f}" for x, y in pts] + ["}", ""]
    text = "\n".join(lines)
    if isinstance(file_obj, (str, os.PathLike)):
        with open(file_obj, "w", encoding="utf-8") as fh:
            fh.write(text)
    else:
        try:
            file_obj.write(text)
        except TypeError:
            file_obj.write(text.encode())



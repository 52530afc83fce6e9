"""Dense correspondence of face scans by feature-based patch segmentation and uniform mesh
resampling (the paper's §3, after Krishnamurthy & Levoy 1996; ``docs/resample.md``).

The face is cut into a fixed layout of four-sided patches whose corners and sides follow the facial
features (:mod:`._layout`); on every scan the patch boundaries are traced on the surface with uniform
arc-length samples (:mod:`._boundary`), each patch is filled with a regular grid (:mod:`._grid`) that is
relaxed by spring forces on the surface (:mod:`._relax`, closest points by :mod:`._surface`), and the
grids are subdivided (2x per level) until the sampling density matches the scan's
(:class:`PatchResampler`, :mod:`._resampler`).

>>> from engine.registration.resample import PatchResampler
>>> resampler = PatchResampler()
>>> resampler.prepare(scans[:8])      # doctest: +SKIP
>>> face = resampler.register(scan)   # doctest: +SKIP
"""

from ._layout import Layout, face_layout, reference_landmarks
from ._resampler import PatchResampler
from ._surface import SurfaceProjector

__all__ = ["PatchResampler", "face_layout", "Layout", "reference_landmarks", "SurfaceProjector"]

"""Spring relaxation of the patch grids on the surface (paper section 3.2: "利用点的合力调整新获得弹性点的位置").

Every grid edge is a zero-rest-length spring, so the net force on a free grid point is proportional to
the mean of its grid neighbours minus the point. A point moves by a fraction of that force and is then
put back onto the surface (closest point). Boundary samples and corners are held: they were placed on
the feature lines by :mod:`._boundary`. The fixed point is a discrete harmonic map of each patch onto
the surface, which spaces the points evenly; on the finer levels the upsampled coarse grid is already
close, so a few sweeps per level suffice (coarse-to-fine like a multigrid).
"""

from __future__ import annotations

import numpy as np

from ._grid import LevelTopology


def relax(x: np.ndarray, topo: LevelTopology, project, iterations: int = 5, step: float = 0.8,
          project_every: int = 1) -> None:
    """Relax the patch interiors of ``x`` (in place); ``project(points) -> points`` maps onto the surface.

    Points of interpolated patches (inside the mouth) relax without projection.
    """
    ids = topo.interior_ids
    operator = topo.neighbours[ids]
    on_surface = ids[topo.interior_projected]
    for it in range(iterations):
        force = operator @ x - x[ids]
        x[ids] += step * force
        if (it + 1) % project_every == 0 or it == iterations - 1:
            x[on_surface] = project(x[on_surface])

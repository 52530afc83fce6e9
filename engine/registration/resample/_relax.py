"""Spring relaxation of the patch grids on the surface (paper section 3.2: "利用点的合力调整新获得弹性点的位置").

Every grid edge is a zero-rest-length spring, so the net force on a free grid point is proportional to
the mean of its grid neighbours minus the point. A point moves by a fraction of the force's component
in the surface's tangent plane and is then put back onto the surface (closest point). Dropping the
normal component matters in concave creases (the upper eyelid fold, the alar groove): there the full
force points into the crease and the closest-point projection would collect whole grid rows in it. Boundary samples and corners are held: they were placed on
the feature lines by :mod:`._boundary`. The fixed point is a discrete harmonic map of each patch onto
the surface, which spaces the points evenly; on the finer levels the upsampled coarse grid is already
close, so a few sweeps per level suffice (coarse-to-fine like a multigrid).
"""

from __future__ import annotations

import numpy as np

from ._boundary import arclength_fractions, uniform_arclength
from ._grid import LevelTopology


def relax(x: np.ndarray, topo: LevelTopology, project_with_normals, iterations: int = 5,
          step: float = 0.8) -> None:
    """Relax the patch interiors of ``x`` (in place).

    ``project_with_normals(points) -> (points, unit normals)`` maps onto the surface. Points of
    interpolated patches (inside the mouth) relax freely, without projection.
    """
    ids = topo.interior_ids
    operator = topo.neighbours[ids]
    surface = topo.interior_projected
    on_surface = ids[surface]
    if not iterations:
        return
    x[on_surface], normals = project_with_normals(x[on_surface])
    for _ in range(iterations):
        force = operator @ x - x[ids]
        tangential = force[surface]
        tangential -= np.einsum("nd,nd->n", tangential, normals)[:, None] * normals
        force[surface] = tangential
        x[ids] += step * force
        x[on_surface], normals = project_with_normals(x[on_surface])


def even_out_grid_lines(x: np.ndarray, topo: LevelTopology, project, rounds: int = 1) -> None:
    """Re-space the points of every interior grid line (columns, then rows) along the line and
    project back (in place): the patch-interior counterpart of the uniform boundary initialisation.

    The spring equilibrium alone is a discrete harmonic map, which shrinks the cells towards the
    shorter side of a tapered patch (the upper eyelid patch has a 29 mm lower side and a 48 mm upper
    side) by a factor of 3 to 5. Each grid line gets the arc-length distribution of the two patch
    sides parallel to it, blended by its position between them (transfinite, like the Coons patch), so
    the spacing is even inside and still meets the boundary samples (which are uniform between knots).
    """
    on_surface = topo.interior_ids[topo.interior_projected]
    for _ in range(rounds):
        for lines, (a, b, w) in ((topo.grid_columns, topo.column_blend), (topo.grid_rows, topo.row_blend)):
            if len(lines.seg_ids) == 0:
                continue
            side_t = arclength_fractions(x, topo.patch_sides)
            target = (1 - w) * side_t[a] + w * side_t[b]
            uniform_arclength(x, lines, target)
            x[on_surface] = project(x[on_surface])

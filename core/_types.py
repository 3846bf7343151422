"""Array aliases used in every signature of the library."""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

#: ``(n, 3) float64`` point coordinates (any unit; results scale with it).
Points = npt.NDArray[np.float64]
#: ``(n, 3) float64`` unit vectors.
Normals = npt.NDArray[np.float64]
#: Any float64 array (weights, distances, curvature ...).
Floats = npt.NDArray[np.float64]
#: ``int64`` indices into a point array; ``-1`` pads ragged neighbour rows.
Indices = npt.NDArray[np.int64]
#: ``int64`` counts per point.
Counts = npt.NDArray[np.int64]
#: Boolean masks.
Mask = npt.NDArray[np.bool_]

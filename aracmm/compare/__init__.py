"""Comparing a scan with its reference: exact distances, Chamfer distance, deviations, ICP.

Pure math on arrays (mm): no files, no printing. The entry point is :func:`compare_scan`
(arrays in, a :class:`ChamferReport` out), told how by one :class:`CompareOptions`;
``aracmm chamfer`` is a thin layer over it.

Method (see ``docs/compare.md`` for the derivations):

- **scan -> reference**: for every measured point, the exact Euclidean distance to the nearest
  point of the reference *surface* (point-to-triangle, not point-to-vertex), against the whole
  reference mesh.
- **reference -> scan**: the reference is sampled uniformly by area (``density`` points per
  mm², seeded), on the part of it the scan could see (the *crop*, below); every sample's exact
  distance to the scan's surface when the scan is a mesh, else to the nearest scan point.
- **crop** (``crop="auto"``), with ``u = -approach`` the direction the probe comes from:
  a reference sample is kept when (1) its triangle faces the probe, ``n . u > facing_min_cos``
  (default 0: any front-facing triangle; vertical and down-facing ones are out), (2) it lies
  inside the scan's *footprint*, the convex hull of the scan points projected along the
  approach direction, and (3) it is not occluded, i.e. the ray from it towards ``u`` hits no
  reference triangle. Nothing in the rule looks at where the scan points are in depth, so
  missing material inside the footprint is never hidden. ``crop="none"`` samples the whole
  reference.
- **report**: both one-sided means, their sum (the paper's eq. 12 with plain, not squared,
  Euclidean distances), RMS and maximum (one-sided Hausdorff) of each side, percentiles,
  counts, the density and seed.
- ``mode="points"``: the plain point-set Chamfer distance between the scan's points and the
  same reference samples, with a KD-tree, for comparison with published numbers. Its floor on a
  perfect scan is about ``1 / (2 sqrt(density)) + 0.383 * pitch`` (see the docs).

Exact point-to-mesh distances come from :class:`MeshIndex`: libigl's AABB tree when the
``libigl`` package is installed, else a pure numpy/scipy method that is exact too (KD-trees over
bounding spheres of the triangles, candidates pruned with a bound that cannot miss the nearest
triangle).

The package, by concern:

- :mod:`~aracmm.compare.options`: :class:`CompareOptions`, the defaults, the errors;
- :mod:`~aracmm.compare.index`: :class:`MeshIndex` and its backends, closest-point and ray
  queries, signed distances;
- :mod:`~aracmm.compare.sampling`: surface sampling, the footprint, facing masks, the crop;
- :mod:`~aracmm.compare.alignment`: Kabsch, the starts, the trimmed ICP and its search;
- :mod:`~aracmm.compare.datum`: the datum fits of ``aracmm align`` (3-2-1, best fit, spheres);
- :mod:`~aracmm.compare.report`: :func:`compare_scan`, :class:`SideStats`,
  :class:`ChamferReport`, the point-set Chamfer distance;
- :mod:`~aracmm.compare.sections`: cross-sections and the arrays of the deviation plots.

Closest points on triangles and the Morton order are :mod:`aracmm.geometry`'s (shared with the
simulator).
"""

from aracmm.compare.alignment import (
    Alignment,
    apply_transform,
    check_rigid,
    icp,
    kabsch,
    principal_axes_guesses,
)
from aracmm.compare.index import (
    Closest,
    MeshIndex,
    default_backend,
    point_mesh_distance,
    signed_distances,
)
from aracmm.compare.options import (
    DEFAULT_APPROACH,
    DEFAULT_DENSITY,
    PERCENTILES,
    Backend,
    CompareInputError,
    CompareOptions,
    NoOverlapError,
    unit_direction,
)
from aracmm.compare.report import ChamferReport, SideStats, compare_scan, point_set_chamfer
from aracmm.compare.sampling import Footprint, crop_samples, facing_mask, footprint, sample_surface
from aracmm.compare.sections import (
    ColumnSection,
    DeviationPlot,
    deviation_colors,
    deviation_plot,
    grid_columns,
    plot_axes,
    section_polylines,
)

__all__ = [
    "DEFAULT_APPROACH",
    "DEFAULT_DENSITY",
    "PERCENTILES",
    "Alignment",
    "Backend",
    "ChamferReport",
    "Closest",
    "ColumnSection",
    "CompareInputError",
    "CompareOptions",
    "DeviationPlot",
    "Footprint",
    "MeshIndex",
    "NoOverlapError",
    "SideStats",
    "apply_transform",
    "check_rigid",
    "compare_scan",
    "crop_samples",
    "default_backend",
    "deviation_colors",
    "deviation_plot",
    "facing_mask",
    "footprint",
    "grid_columns",
    "icp",
    "kabsch",
    "plot_axes",
    "point_mesh_distance",
    "point_set_chamfer",
    "principal_axes_guesses",
    "sample_surface",
    "section_polylines",
    "signed_distances",
    "unit_direction",
]

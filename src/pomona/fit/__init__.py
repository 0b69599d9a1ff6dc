"""Sphere models and estimators; multi-sphere detection; fruit size better than a sphere.

Public API:

- :class:`SphereFit`, :func:`fit_sphere_lsq` (Kåsa + geometric least squares)
- :class:`RansacParams`, :data:`APPLE3D`, :func:`fit_sphere_ransac` (vectorised MSAC + LO-RANSAC)
- :data:`COMPOSITION`, :func:`detect_spheres` (several touching spheres)
- :class:`FruitSize`, :func:`measure_fruit` (maximum cross-section diameter: spheroid, ellipsoid
  or sphere)
- :class:`SpheroidFit`, :func:`fit_spheroid` (the default shape model behind ``measure_fruit``:
  a spheroid with a taper)
- :class:`EllipsoidFit`, :func:`fit_ellipsoid` (the earlier shape model, ``model="ellipsoid"``)
"""

from pomona.fit.ellipsoid import EllipsoidFit, fit_ellipsoid
from pomona.fit.measure import FruitSize, measure_fruit, sphere_coverage
from pomona.fit.multi import COMPOSITION, detect_spheres
from pomona.fit.ransac import APPLE3D, RansacParams, fit_sphere_ransac
from pomona.fit.sphere import SphereFit, fit_sphere_lsq, sphere_residuals
from pomona.fit.spheroid import SpheroidFit, fit_spheroid, max_width_factor, spheroid_residuals

__all__ = [
    "APPLE3D",
    "COMPOSITION",
    "EllipsoidFit",
    "FruitSize",
    "RansacParams",
    "SphereFit",
    "SpheroidFit",
    "detect_spheres",
    "fit_ellipsoid",
    "fit_sphere_lsq",
    "fit_sphere_ransac",
    "fit_spheroid",
    "max_width_factor",
    "measure_fruit",
    "sphere_coverage",
    "sphere_residuals",
    "spheroid_residuals",
]

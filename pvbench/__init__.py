"""pvbench: synthetic data and benchmarks for PVNet-style 6D pose estimation.

Conventions (fixed for the whole code base; README.md, "Conventions"):

* Units: metres and radians in memory; BOP files use millimetres, converted
  once at the I/O boundary (:mod:`pvbench.dataset`).
* Camera: OpenCV (x right, y down, z forward). A pose is ``T_m2c``, a 4x4
  float64 matrix with ``X_c = R @ X_m + t``.
"""

__version__ = "0.1.0"

"""The compiled parts of drivelog; everything else is configured in pyproject.toml.

Both extensions call libsumo's C++ API, found at run time in the already-loaded ``_libsumo`` module (no SUMO
headers or libraries at build time). Both are optional: without a C++ compiler the install still succeeds and
drivelog falls back to libsumo's Python API (same bytes, slower).

* ``drivelog.ingest._sumostep`` (ingest/_sumostep.cpp): libsumo's simulation step with the GIL released, so the
  recorder's writer thread runs while SUMO computes (recording about 20% slower without it).
* ``drivelog.ingest._capture`` (ingest/_capture.cpp): one tick's state (every vehicle's columns, the ego's
  leader, lights, lane and route values) in one call with the GIL released (``drivelog.ingest.sim.capture``).
"""

from setuptools import Extension, setup

_FLAGS = ["-O2", "-std=c++17", "-ffp-contract=off", "-fno-builtin-sin", "-fno-builtin-cos"]
"""No fused multiply-adds, no sin+cos fused into sincos: every value is the Python path's, bit for bit."""

setup(ext_modules=[
    Extension("drivelog.ingest._sumostep", sources=["ingest/_sumostep.cpp"], language="c++",
              extra_compile_args=["-O2", "-std=c++17"], optional=True),
    Extension("drivelog.ingest._capture", sources=["ingest/_capture.cpp"], language="c++",
              extra_compile_args=_FLAGS, optional=True),
])

"""The one compiled part of drivelog; everything else is configured in pyproject.toml.

``drivelog.ingest._sumostep`` (ingest/_sumostep.cpp) is libsumo's simulation step with the GIL released, so the
recorder's writer thread runs while SUMO computes. It is optional: without a C++ compiler the install still
succeeds and drivelog falls back to libsumo's own step (recording about 20% slower, same bytes).
"""

from setuptools import Extension, setup

setup(ext_modules=[Extension("drivelog.ingest._sumostep", sources=["ingest/_sumostep.cpp"], language="c++",
                             extra_compile_args=["-O2", "-std=c++17"], optional=True)])

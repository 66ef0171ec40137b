"""The compiled parts of drivelog; everything else is configured in pyproject.toml.

The two ingest extensions call libsumo's C++ API, found at run time in the already-loaded ``_libsumo`` module
(no SUMO headers or libraries at build time). Every extension is optional: without a C++ compiler the install
still succeeds and drivelog falls back to Python (libsumo's Python API; the Python chunk walk), with the same
bytes, slower.

* ``drivelog.ingest._sumostep`` (ingest/_sumostep.cpp): libsumo's simulation step with the GIL released, so the
  recorder's writer thread runs while SUMO computes (recording about 20% slower without it).
* ``drivelog.ingest._capture`` (ingest/_capture.cpp): one tick's state (every vehicle's columns, the ego's
  leader, lights, lane and route values) in one call with the GIL released (``drivelog.ingest.sim.capture``),
  and with the tick rules (leader, light countdown, red crossing, outcome) and the step itself in that call
  (``drivelog.ingest.sim.tickrules``).
* ``drivelog.store._chunkwalk`` (store/_chunkwalk.cpp): the indexer's walk of a decompressed MCAP chunk and
  the cutting of its actor columns, two calls per chunk instead of Python per message (``drivelog.store
  .mcap_scan``, ``drivelog.store.actor_columns``).
"""

from setuptools import Extension, setup

_FLAGS = ["-O2", "-std=c++17", "-ffp-contract=off", "-fno-builtin-sin", "-fno-builtin-cos"]
"""No fused multiply-adds, no sin+cos fused into sincos: every value is the Python path's, bit for bit."""

setup(ext_modules=[
    Extension("drivelog.ingest._sumostep", sources=["ingest/_sumostep.cpp"], language="c++",
              depends=["ingest/_nogil.h"], extra_compile_args=["-O2", "-std=c++17"], optional=True),
    Extension("drivelog.ingest._capture", sources=["ingest/_capture.cpp"], language="c++",
              depends=["ingest/_nogil.h", "ingest/_capture_api.h", "ingest/_capture_state.h",
                       "ingest/_capture_gather.h", "ingest/_capture_turn.h", "ingest/_capture_rules.h",
                       "ingest/_capture_results.h", "ingest/_capture_fields.h"],
              extra_compile_args=_FLAGS, optional=True),
    Extension("drivelog.store._chunkwalk", sources=["store/_chunkwalk.cpp"], language="c++",
              extra_compile_args=["-O2", "-std=c++17"], optional=True),
    Extension("drivelog.store._encode", sources=["store/_encode.cpp"], language="c++",
              extra_compile_args=["-O2", "-std=c++17"], optional=True),
])

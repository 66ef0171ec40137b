"""Stub of ``drivelog.ingest._sumostep`` (ingest/_sumostep.cpp): libsumo's step and load with the GIL
released."""

def bind(path: str, /) -> bool:
    """Find ``libsumo::Simulation::step`` in the already-loaded ``_libsumo`` extension at ``path``."""

def step(time: float, /) -> None:
    """``libsumo.simulationStep(time)`` with the GIL released (RuntimeError for a C++ exception)."""

def load(args: list[str], /) -> None:
    """``libsumo.load(args)`` (SUMO options, no binary) with the GIL released."""

def can_load() -> bool:
    """Whether ``bind`` found ``libsumo::Simulation::load``."""

"""drivelog: record, store, replay and train from driving-simulation telemetry."""

from drivelog.version import __version__

__all__ = ["__version__"]

"""The one place the package version lives at runtime."""

from importlib import metadata

try:
    __version__ = metadata.version("drivelog")
except metadata.PackageNotFoundError:  # running from a source tree without an install
    __version__ = "0.0.0+unknown"

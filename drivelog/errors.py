"""The drivelog exception tree.

::

    DrivelogError                 root: the CLI turns any of these into one line on stderr
    ├── UsageError                bad input a user can fix (exit code 2); ``flag`` names the option to change
    │   ├── ConfigError           a config value is out of range or inconsistent
    │   └── NotFoundError         a run, file, scenario or checkpoint that does not exist
    ├── FormatError               a file or message that is not what the data contract says (exit code 2)
    │   └── TruncatedError        a recording that ends early (crashed recorder); recoverable with doctor
    ├── SimulationError           SUMO refused or failed
    ├── StoreError                the catalog or Parquet tables failed
    ├── KafkaError                the broker or a client failed (unreachable, delivery failure)
    └── TrainError                a trainer failed

Foreign exceptions are translated where the foreign library is called (``raise X(...) from exc``).
"""

from __future__ import annotations


class DrivelogError(Exception):
    """Root of every error drivelog raises on purpose."""

    exit_code: int = 1


class UsageError(DrivelogError):
    """Bad input that the user can correct; ``flag`` names the option to change, when there is one."""

    exit_code = 2

    def __init__(self, message: str, *, flag: str | None = None) -> None:
        self.flag = flag
        super().__init__(f"{message} (check {flag})" if flag else message)


class ConfigError(UsageError):
    """A configuration value is out of range or inconsistent with another."""


class NotFoundError(UsageError):
    """A run, file, scenario, view or checkpoint that does not exist."""


class FormatError(DrivelogError):
    """A file or message that does not follow the data contract."""

    exit_code = 2


class TruncatedError(FormatError):
    """A recording that ends before its summary: a crashed recorder. ``drivelog doctor --recover`` salvages it."""


class SimulationError(DrivelogError):
    """SUMO refused a command or failed."""


class SimulationBusyError(SimulationError):
    """A simulation was started while another is open in the same process (libsumo runs one per process)."""


class StoreError(DrivelogError):
    """The DuckDB catalog or the Parquet tables failed."""


class KafkaError(DrivelogError):
    """The Kafka broker or a client failed: unreachable bootstrap, delivery failure, missing java or mvn."""


class TrainError(DrivelogError):
    """A trainer failed."""

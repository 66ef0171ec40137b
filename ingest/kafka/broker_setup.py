"""Kafka broker set-up: its config, the files it is started with, its jars (fetched once with mvn), java.

Split from :mod:`drivelog.ingest.kafka.broker`, which runs and stops the process.
"""

from __future__ import annotations

import base64
import logging
import os
import shutil
import subprocess
import uuid
from dataclasses import dataclass
from pathlib import Path

from drivelog.errors import ConfigError, KafkaError

log = logging.getLogger("drivelog.ingest.kafka.broker")

KAFKA_VERSION = "4.4.0"
"""Default Kafka release; overrides the pom's ``kafka.version`` through ``BrokerConfig.kafka_version``."""
POM_PATH = Path(__file__).parent / "pom.xml"
DEFAULT_CACHE_DIR = Path.home() / ".cache" / "drivelog" / "kafka"
HOST = "127.0.0.1"
PROPERTIES_FILE, LOG4J_FILE, PID_FILE, STATE_FILE, STDOUT_FILE = (
    "server.properties", "log4j2.properties", "broker.pid", "broker.json", "broker.out")


JVM_PERFORMANCE_OPTS = ("-server", "-XX:+UseG1GC", "-XX:MaxGCPauseMillis=20", "-XX:InitiatingHeapOccupancyPercent=35",
                        "-XX:+ExplicitGCInvokesConcurrent")
"""The G1 settings Kafka's ``kafka-run-class.sh`` starts a broker with (``KAFKA_JVM_PERFORMANCE_OPTS``). Without
them Java 17's G1 aims at 200 ms pauses: the broker's young collections, every ~50 s at 20 Hz telemetry, took
18-49 ms and were most of the produce -> archive latency tail (docs/performance.md); with them 7-25 ms."""


@dataclass(frozen=True, kw_only=True)
class BrokerConfig:
    """Where and how the local broker runs."""

    data_dir: Path
    """Folder that owns the broker's config, logs, pid file and partitions; created when missing."""
    port: int = 19092
    """Client (PLAINTEXT) port on 127.0.0.1."""
    controller_port: int = 19093
    """KRaft controller port on 127.0.0.1; fixed once the data dir is formatted."""
    cache_dir: Path = DEFAULT_CACHE_DIR
    """Jar cache root; jars live in ``<cache_dir>/<kafka_version>/libs``. Keep it outside the repo."""
    kafka_version: str = KAFKA_VERSION
    """Apache Kafka release of ``org.apache.kafka:kafka_2.13`` on Maven Central (4.x)."""
    heap_opts: tuple[str, ...] = ("-Xms512m", "-Xmx1g")
    """JVM heap flags of the broker."""
    jvm_opts: tuple[str, ...] = JVM_PERFORMANCE_OPTS
    """Further JVM flags of the broker (default: Kafka's own launcher's, :data:`JVM_PERFORMANCE_OPTS`)."""
    ready_timeout_s: float = 60.0
    """Seconds ``start`` waits for the broker to answer a metadata request."""
    stop_timeout_s: float = 30.0
    """Seconds ``stop`` waits after SIGTERM before it sends SIGKILL."""

    def __post_init__(self) -> None:
        # The paths go into java command lines, config files and the pid check: make them independent of cwd.
        object.__setattr__(self, "data_dir", Path(self.data_dir).absolute())
        object.__setattr__(self, "cache_dir", Path(self.cache_dir).expanduser().absolute())
        for name in ("port", "controller_port"):
            value = getattr(self, name)
            if not 1 <= value <= 65535:
                raise ConfigError(f"{name} {value} is not a TCP port", flag=f"--{name.replace('_', '-')}")
        if self.port == self.controller_port:
            raise ConfigError("port and controller port must differ", flag="--controller-port")

    @property
    def bootstrap(self) -> str:
        """``host:port`` for clients."""
        return f"{HOST}:{self.port}"

    @property
    def libs_dir(self) -> Path:
        """The jar folder: the broker's classpath."""
        return self.cache_dir / self.kafka_version / "libs"

    @property
    def jars_marker(self) -> Path:
        """Written after a complete jar fetch; while it is missing, ``fetch_jars`` runs mvn."""
        return self.libs_dir.parent / "libs.complete"

    @property
    def log_dirs(self) -> Path:
        """Kafka's ``log.dirs``: partitions and the KRaft metadata log."""
        return self.data_dir / "data"

    @property
    def server_log(self) -> Path:
        return self.data_dir / "server.log"

    def file(self, name: str) -> Path:
        """One of the files ``data_dir`` holds (the ``*_FILE`` constants)."""
        return self.data_dir / name


def render_server_properties(config: BrokerConfig) -> str:
    """``server.properties`` of a single-node KRaft broker listening on 127.0.0.1 only."""
    controller = f"{HOST}:{config.controller_port}"
    listeners = f"PLAINTEXT://{config.bootstrap},CONTROLLER://{controller}"
    entries = {
        "process.roles": "broker,controller",
        "node.id": "1",
        "controller.quorum.bootstrap.servers": controller,
        "listeners": listeners,
        "advertised.listeners": listeners,
        "inter.broker.listener.name": "PLAINTEXT",
        "controller.listener.names": "CONTROLLER",
        "listener.security.protocol.map": "CONTROLLER:PLAINTEXT,PLAINTEXT:PLAINTEXT",
        "log.dirs": str(config.log_dirs).replace("\\", "\\\\"),
        # One broker: every internal topic has one replica and an ISR of one.
        "offsets.topic.replication.factor": "1",
        "transaction.state.log.replication.factor": "1",
        "transaction.state.log.min.isr": "1",
        "share.coordinator.state.topic.replication.factor": "1",
        "share.coordinator.state.topic.min.isr": "1",
        "min.insync.replicas": "1",
        # Tests and CI join groups right after start; the 3 s default delay would only slow them.
        "group.initial.rebalance.delay.ms": "0",
        # After a crash (SIGKILL) the controller waits out the dead incarnation's session before the restarted
        # broker is unfenced: 4 s instead of the default 9 s keeps a crash-restart close to a clean start.
        "broker.session.timeout.ms": "4000",
        "broker.heartbeat.interval.ms": "1000",
    }
    lines = ["# Written by drivelog.ingest.kafka.broker on every start; edits are overwritten."]
    return "\n".join(lines + [f"{key}={value}" for key, value in entries.items()]) + "\n"


_LOG4J2_TEMPLATE = """# Written by drivelog.ingest.kafka.broker on every start.
status = warn
# Kafka logs its own shutdown from a JVM shutdown hook: log4j must not stop before it.
shutdownHook = disable
appender.file.type = RollingFile
appender.file.name = FILE
appender.file.fileName = {log}
appender.file.filePattern = {log}.%i
appender.file.layout.type = PatternLayout
appender.file.layout.pattern = [%d] %p %m (%c)%n
appender.file.policies.type = Policies
appender.file.policies.size.type = SizeBasedTriggeringPolicy
appender.file.policies.size.size = 50MB
appender.file.strategy.type = DefaultRolloverStrategy
appender.file.strategy.max = 3
rootLogger.level = INFO
rootLogger.appenderRef.file.ref = FILE
logger.request.name = kafka.request.logger
logger.request.level = WARN
"""


def render_log4j2_properties(config: BrokerConfig) -> str:
    """A log4j2 properties config that sends every logger to ``server.log`` (rolled at 50 MB, 3 kept)."""
    return _LOG4J2_TEMPLATE.format(log=str(config.server_log).replace("\\", "\\\\"))


def random_cluster_id() -> str:
    """A Kafka ``Uuid`` string (22 chars of URL-safe base64), as ``StorageTool random-uuid`` makes."""
    while True:
        raw = uuid.uuid4().bytes
        text = base64.urlsafe_b64encode(raw).decode().rstrip("=")
        if not text.startswith("-") and raw not in (bytes(16), bytes(15) + b"\x01"):  # Kafka reserves these
            return text


def jars_ready(config: BrokerConfig) -> bool:
    """True when the jar cache is complete, so ``fetch_jars`` will not run ``mvn``."""
    return config.jars_marker.is_file() and config.libs_dir.is_dir()


def fetch_jars(config: BrokerConfig) -> Path:
    """Fetch kafka_2.13 and its runtime jars (plus log4j2) into ``config.libs_dir`` once; return that folder.

    Idempotent: a marker written after a successful copy makes later calls return at once. The copy goes to a
    temporary folder first, so an interrupted fetch never leaves a half-filled cache that looks complete.
    """
    if jars_ready(config):
        return config.libs_dir
    mvn = shutil.which("mvn")
    if mvn is None:
        raise KafkaError("mvn not found on PATH: install Maven 3.8+ (apt-get install maven) for Kafka's jars")
    version_dir = config.libs_dir.parent
    version_dir.mkdir(parents=True, exist_ok=True)
    pom = version_dir / "pom.xml"  # a copy, so mvn never writes next to the installed package
    shutil.copyfile(POM_PATH, pom)
    partial = version_dir / f"libs.partial-{os.getpid()}"
    shutil.rmtree(partial, ignore_errors=True)
    cmd = [mvn, "-q", "-B", "-f", str(pom), f"-Dkafka.version={config.kafka_version}",
           "dependency:copy-dependencies", "-DincludeScope=runtime", f"-DoutputDirectory={partial}"]
    log.info("fetching Kafka %s jars with mvn into %s", config.kafka_version, config.libs_dir)
    try:
        done = subprocess.run(cmd, capture_output=True, text=True, timeout=900, check=False)
    except subprocess.TimeoutExpired as exc:
        raise KafkaError("mvn did not finish fetching the Kafka jars in 900 s") from exc
    jars = sorted(p.name for p in partial.glob("*.jar"))
    if done.returncode != 0 or not any(name.startswith("kafka_2.13-") for name in jars):
        shutil.rmtree(partial, ignore_errors=True)
        detail = _first_error(done.stdout + done.stderr) or f"exit code {done.returncode}"
        raise KafkaError(f"mvn could not fetch Kafka {config.kafka_version} jars: {detail}")
    shutil.rmtree(config.libs_dir, ignore_errors=True)
    os.replace(partial, config.libs_dir)
    config.jars_marker.write_text("\n".join(jars) + "\n")
    return config.libs_dir


def _first_error(text: str) -> str:
    """The first line that reads like an error (else the last line) of a tool's output, at most 300 chars."""
    lines = [line.strip() for line in text.splitlines() if line.strip()]
    errors = [line for line in lines if "ERROR" in line or "Exception" in line]
    return (errors[0] if errors else lines[-1] if lines else "")[:300]


def find_java() -> str:
    """The ``java`` on PATH; raises ``KafkaError`` naming what to install when there is none."""
    java = shutil.which("java")
    if java is None:
        raise KafkaError("java not found on PATH: install Java 17+ (apt-get install openjdk-17-jre-headless)")
    return java


def free_port_pair(first: int = 29092, tries: int = 200) -> tuple[int, int]:
    """Two consecutive free ports on 127.0.0.1 from ``first`` upwards (client, controller), for a broker of
    one's own beside another (tests, benchmarks)."""
    import socket

    for port in range(first, first + 2 * tries, 2):
        try:
            for candidate in (port, port + 1):
                with socket.socket() as sock:
                    sock.bind((HOST, candidate))
        except OSError:
            continue
        return port, port + 1
    raise KafkaError(f"no two free consecutive ports on {HOST} from {first}")

"""A real single-node Apache Kafka 4.x broker (KRaft, broker and controller in one JVM), run from Maven jars.

Jars are fetched once with ``mvn`` into a cache outside the repo (``~/.cache/drivelog/kafka/<version>/libs``).
The broker listens on 127.0.0.1 only and keeps all it owns in ``data_dir``: ``server.properties`` and
``log4j2.properties`` (rewritten on every start), ``server.log`` (the broker's log), ``broker.out`` (JVM
stdout/stderr), ``broker.pid`` (while it runs), ``broker.json`` (ports, version, cluster id) and ``data/``
(``log.dirs``). ``start`` formats ``data/`` once and reuses it, so records survive a stop, a SIGKILL and a
restart. The process is detached (own session): it outlives the Python process that started it, until ``stop``
or ``kill``.
"""

from __future__ import annotations

import base64
import contextlib
import json
import logging
import os
import shutil
import signal
import socket
import subprocess
import time
import uuid
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Self

from drivelog.errors import ConfigError, KafkaError

log = logging.getLogger(__name__)

KAFKA_VERSION = "4.4.0"
"""Default Kafka release; overrides the pom's ``kafka.version`` through ``BrokerConfig.kafka_version``."""
POM_PATH = Path(__file__).parent / "kafka" / "pom.xml"
DEFAULT_CACHE_DIR = Path.home() / ".cache" / "drivelog" / "kafka"
HOST = "127.0.0.1"
PROPERTIES_FILE, LOG4J_FILE, PID_FILE, STATE_FILE, STDOUT_FILE = (
    "server.properties", "log4j2.properties", "broker.pid", "broker.json", "broker.out")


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


@dataclass(frozen=True, kw_only=True)
class BrokerHandle:
    """A running broker. A context manager: leaving the block stops the broker if this handle started it."""

    config: BrokerConfig
    pid: int
    started: bool
    """False when ``start`` found the broker already running and launched nothing."""
    ready_s: float
    """Seconds from launch (or from the check, when already running) until it answered metadata."""

    @property
    def bootstrap(self) -> str:
        return self.config.bootstrap

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc: object) -> None:
        if self.started:
            stop(self.config)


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
    lines = ["# Written by drivelog.ingest.broker on every start; edits are overwritten."]
    return "\n".join(lines + [f"{key}={value}" for key, value in entries.items()]) + "\n"


_LOG4J2_TEMPLATE = """# Written by drivelog.ingest.broker on every start.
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


def _java_cmd(config: BrokerConfig, java: str, heap: tuple[str, ...], main: str) -> list[str]:
    return [java, *heap, "-Djava.awt.headless=true", f"-Dlog4j2.configurationFile={config.file(LOG4J_FILE)}",
            "-cp", str(config.libs_dir / "*"), main]


def _pid_alive(pid: int, config: BrokerConfig) -> bool:
    """True while ``pid`` is a live (not zombie) ``kafka.Kafka`` JVM of ``config``'s data dir."""
    with contextlib.suppress(ChildProcessError):  # reap our own exited child, so it does not linger as zombie
        os.waitpid(pid, os.WNOHANG)
    try:
        os.kill(pid, 0)
    except (ProcessLookupError, PermissionError):  # gone, or a pid reused by another user
        return False
    proc = Path(f"/proc/{pid}")
    try:
        if (proc / "stat").read_text().rsplit(")", 1)[1].split()[0] in "ZX":
            # A killed JVM's main thread turns zombie while its other threads still exit and hold the sockets.
            return len(os.listdir(proc / "task")) > 1
        cmdline = (proc / "cmdline").read_bytes()  # a reused pid is not our broker
        return os.fsencode(config.file(PROPERTIES_FILE)) in cmdline.split(b"\0")
    except (OSError, IndexError):
        return True  # no /proc (not Linux): trust kill(0)


def _running_pid(config: BrokerConfig) -> int | None:
    """Pid of the broker owning ``data_dir``, or None; removes a stale pid file."""
    try:
        pid = int(config.file(PID_FILE).read_text().strip())
    except (OSError, ValueError):
        return None
    if _pid_alive(pid, config):
        return pid
    config.file(PID_FILE).unlink(missing_ok=True)
    return None


def _check_port_free(port: int, flag: str) -> None:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)  # like the JVM: TIME_WAIT is no conflict
        try:
            sock.bind((HOST, port))
        except OSError as exc:
            message = f"port {port} on {HOST} is in use by another process; choose another with {flag}"
            raise KafkaError(message) from exc


def _read_state(config: BrokerConfig) -> dict[str, object]:
    try:
        state = json.loads(config.file(STATE_FILE).read_text())
        return state if isinstance(state, dict) else {}
    except (OSError, ValueError):
        return {}


def _format_storage(config: BrokerConfig, java: str) -> str:
    """Format ``log_dirs`` once (``--standalone``); return the cluster id (the existing one, if formatted)."""
    meta = config.log_dirs / "meta.properties"
    if meta.is_file():
        previous = _read_state(config).get("controller_port")
        if previous not in (None, config.controller_port):
            raise ConfigError(f"{config.data_dir} was formatted with controller port {previous}",
                              flag="--controller-port")
        for line in meta.read_text().splitlines():
            if line.startswith("cluster.id="):
                return line.split("=", 1)[1].strip()
        raise KafkaError(f"{meta} has no cluster.id; remove {config.data_dir} to start afresh")
    cluster_id = random_cluster_id()
    cmd = _java_cmd(config, java, ("-Xmx512m",), "kafka.tools.StorageTool")
    cmd += ["format", "--standalone", "-t", cluster_id, "-c", str(config.file(PROPERTIES_FILE))]
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=120, check=False)
    if done.returncode != 0:
        raise KafkaError(f"kafka StorageTool format failed: {_first_error(done.stdout + done.stderr)}")
    return cluster_id


def _launch(config: BrokerConfig, java: str) -> int:
    """Start ``kafka.Kafka`` detached (new session, output to ``broker.out``); return its pid."""
    cmd = _java_cmd(config, java, config.heap_opts, "kafka.Kafka") + [str(config.file(PROPERTIES_FILE))]
    with open(config.file(STDOUT_FILE), "ab") as out:
        process = subprocess.Popen(cmd, stdin=subprocess.DEVNULL, stdout=out, stderr=subprocess.STDOUT,
                                   cwd=config.data_dir, start_new_session=True, close_fds=True)
    config.file(PID_FILE).write_text(f"{process.pid}\n")
    return process.pid


def _attach(config: BrokerConfig, pid: int) -> BrokerHandle:
    """The handle of a broker that already runs from ``data_dir`` (on the port asked for)."""
    running_port = _read_state(config).get("port")
    if running_port not in (None, config.port):
        raise KafkaError(f"a broker from {config.data_dir} already runs on port {running_port}; "
                         f"stop it first (drivelog kafka down --data-dir {config.data_dir})")
    ready_s = wait_ready(config.bootstrap, config.ready_timeout_s, alive=lambda: _pid_alive(pid, config))
    return BrokerHandle(config=config, pid=pid, started=False, ready_s=ready_s)


def start(config: BrokerConfig) -> BrokerHandle:
    """Start the broker (formatting ``data_dir`` on first use) and wait until it answers; idempotent.

    Raises ``KafkaError`` when java or mvn is missing, a port is taken, or the broker is not ready within
    ``ready_timeout_s`` (it is then killed, so nothing is left running).
    """
    running = _running_pid(config)
    if running is not None:
        return _attach(config, running)
    _check_port_free(config.port, "--port")
    _check_port_free(config.controller_port, "--controller-port")
    java = find_java()
    fetch_jars(config)
    config.data_dir.mkdir(parents=True, exist_ok=True)
    config.file(PROPERTIES_FILE).write_text(render_server_properties(config))
    config.file(LOG4J_FILE).write_text(render_log4j2_properties(config))
    cluster_id = _format_storage(config, java)
    launched = time.monotonic()
    pid = _launch(config, java)
    state = {"pid": pid, "port": config.port, "controller_port": config.controller_port,
             "kafka_version": config.kafka_version, "cluster_id": cluster_id, "started_unix_s": time.time()}
    config.file(STATE_FILE).write_text(json.dumps(state, indent=2) + "\n")
    try:
        wait_ready(config.bootstrap, config.ready_timeout_s, alive=lambda: _pid_alive(pid, config))
    except KafkaError as exc:
        kill(config)
        raise KafkaError(f"{exc}; see {config.server_log}") from exc
    return BrokerHandle(config=config, pid=pid, started=True, ready_s=time.monotonic() - launched)


def wait_ready(bootstrap: str, timeout_s: float = 60.0, *, alive: Callable[[], bool] | None = None) -> float:
    """Poll ``bootstrap`` with AdminClient metadata requests until a broker answers; return seconds waited.

    ``alive``, when given, is checked between polls so that a broker process that died fails fast.
    Raises ``KafkaError`` after ``timeout_s`` seconds.
    """
    from confluent_kafka import KafkaException
    from confluent_kafka.admin import AdminClient

    began = time.monotonic()
    # log_level 0: librdkafka would print "connection refused" to stderr on every poll before the port opens.
    settings = {"bootstrap.servers": bootstrap, "log_level": 0, "error_cb": lambda err: None}
    admin = AdminClient(settings)  # type: ignore[arg-type]
    while True:
        remaining_s = timeout_s - (time.monotonic() - began)
        try:
            metadata = admin.list_topics(timeout=max(0.5, min(2.0, remaining_s)))
            if metadata.brokers:  # a fenced (still starting) broker is not listed yet
                return time.monotonic() - began
        except KafkaException:
            pass
        if alive is not None and not alive():
            raise KafkaError(f"the Kafka broker for {bootstrap} exited during startup")
        if time.monotonic() - began >= timeout_s:
            raise KafkaError(f"no Kafka broker answered at {bootstrap} within {timeout_s:.0f} s")
        time.sleep(0.2)


def status(config: BrokerConfig) -> dict[str, object] | None:
    """The running broker of ``data_dir`` (pid, bootstrap, version, cluster id, paths, uptime_s), or None."""
    pid = _running_pid(config)
    if pid is None:
        return None
    state = _read_state(config)
    port, started = state.get("port", config.port), state.get("started_unix_s")
    uptime_s = time.time() - started if isinstance(started, (int, float)) else None
    keys = ("controller_port", "kafka_version", "cluster_id")
    return {"pid": pid, "bootstrap": f"{HOST}:{port}", "port": port, **{key: state.get(key) for key in keys},
            "data_dir": str(config.data_dir), "log": str(config.server_log), "uptime_s": uptime_s}


def stop(config: BrokerConfig) -> bool:
    """Stop the broker gracefully (SIGTERM, then SIGKILL after ``stop_timeout_s``); idempotent.

    Returns True when a running broker was stopped, False when none was running.
    """
    return _end(config, graceful=True)


def kill(config: BrokerConfig) -> bool:
    """SIGKILL the broker at once, as a crash would; True when one was running. For crash-recovery tests."""
    return _end(config, graceful=False)


def _end(config: BrokerConfig, *, graceful: bool) -> bool:
    """Signal the broker (SIGTERM if ``graceful``, then SIGKILL) until it is gone; True if one was running."""
    pid = _running_pid(config)
    if pid is None:
        return False
    signals = [(signal.SIGTERM, config.stop_timeout_s)] if graceful else []
    for sig, timeout_s in signals + [(signal.SIGKILL, 10.0)]:
        with contextlib.suppress(ProcessLookupError):
            os.kill(pid, sig)
        deadline = time.monotonic() + timeout_s
        while _pid_alive(pid, config) and time.monotonic() < deadline:
            time.sleep(0.1)
        if not _pid_alive(pid, config):
            config.file(PID_FILE).unlink(missing_ok=True)
            return True
        log.warning("broker pid %d outlived %s for %.0f s", pid, sig.name, timeout_s)
    raise KafkaError(f"broker pid {pid} survived SIGKILL")

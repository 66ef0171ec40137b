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

import contextlib
import json
import logging
import os
import signal
import socket
import subprocess
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Self

from drivelog.errors import ConfigError, KafkaError
from drivelog.ingest.kafka.broker_setup import (  # noqa: F401 - re-exported: the broker API is one module
    DEFAULT_CACHE_DIR,
    HOST,
    KAFKA_VERSION,
    LOG4J_FILE,
    PID_FILE,
    POM_PATH,
    PROPERTIES_FILE,
    STATE_FILE,
    STDOUT_FILE,
    BrokerConfig,
    _first_error,
    fetch_jars,
    find_java,
    free_port_pair,
    jars_ready,
    random_cluster_id,
    render_log4j2_properties,
    render_server_properties,
)

log = logging.getLogger(__name__)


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


def _threads_left(pid: int) -> str:
    """What holds a killed process up, for the error: its threads' states and kernel wait channels."""
    states: list[str] = []
    try:
        for tid in sorted(os.listdir(f"/proc/{pid}/task")):
            task = Path(f"/proc/{pid}/task/{tid}")
            state = (task / "stat").read_text().rsplit(")", 1)[1].split()[0]
            states.append(f"{state}:{(task / 'wchan').read_text().strip() or '-'}")
    except (OSError, IndexError):
        pass
    counts = Counter(states)
    return f"{len(states)} threads left: " + ", ".join(f"{n} x {s}" for s, n in counts.most_common(6))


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
    cmd = _java_cmd(config, java, (*config.heap_opts, *config.jvm_opts), "kafka.Kafka") + [
        str(config.file(PROPERTIES_FILE))]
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


_KILL_WAIT_S = 300.0
"""How long a SIGKILLed broker may take to be gone: the kernel tears a JVM down thread by thread, and a thread
in uninterruptible I/O (an fsync on a slow disk) holds the rest; 10 s was once too short on a loaded VM, and 60 s
with the test files running two at a time (a thread still running after 60 s, the rest a zombie). The wait ends
as soon as the process is gone; past it the broker is reported as surviving SIGKILL."""


def _end(config: BrokerConfig, *, graceful: bool) -> bool:
    """Signal the broker (SIGTERM if ``graceful``, then SIGKILL) until it is gone; True if one was running."""
    pid = _running_pid(config)
    if pid is None:
        return False
    signals = [(signal.SIGTERM, config.stop_timeout_s)] if graceful else []
    for sig, timeout_s in signals + [(signal.SIGKILL, _KILL_WAIT_S)]:
        with contextlib.suppress(ProcessLookupError):
            os.kill(pid, sig)
        deadline = time.monotonic() + timeout_s
        while _pid_alive(pid, config) and time.monotonic() < deadline:
            time.sleep(0.1)
        if not _pid_alive(pid, config):
            config.file(PID_FILE).unlink(missing_ok=True)
            return True
        log.warning("broker pid %d outlived %s for %.0f s", pid, sig.name, timeout_s)
    raise KafkaError(f"broker pid {pid} survived SIGKILL ({_threads_left(pid)})")

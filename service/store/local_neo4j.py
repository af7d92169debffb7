"""The project's own Neo4j: the real 5.26 Community engine from Maven Central jars, on 127.0.0.1.

``launcher/pom.xml`` resolves ``org.neo4j:neo4j`` and ``org.neo4j:neo4j-bolt`` and compiles a small Java main
(``launcher/src/main/java/ssg/Neo4jLauncher.java``). This module builds it once, writes a ``neo4j.conf`` into the
data directory, starts the JVM in the background with a pid file, waits until Bolt answers, and stops it with
SIGTERM (a clean shutdown). One instance per data directory.
"""

from __future__ import annotations

import contextlib
import os
import shutil
import signal
import socket
import subprocess
import time
from dataclasses import dataclass
from pathlib import Path

from service.errors import SSGError

LAUNCHER_DIR = Path(__file__).resolve().parent / "launcher"
_MAIN_CLASS = "ssg.Neo4jLauncher"
# The module openings that Neo4j's own server script passes to a Java 17 JVM.
_JVM_OPENS = (
    "--add-opens=java.base/java.nio=ALL-UNNAMED",
    "--add-opens=java.base/java.io=ALL-UNNAMED",
    "--add-opens=java.base/java.lang=ALL-UNNAMED",
    "--add-opens=java.base/java.util=ALL-UNNAMED",
    "--add-opens=java.base/java.util.concurrent=ALL-UNNAMED",
    "--add-opens=java.base/sun.nio.ch=ALL-UNNAMED",
    "--add-exports=java.base/sun.nio.ch=ALL-UNNAMED",
    "--add-exports=jdk.unsupported/sun.misc=ALL-UNNAMED",
    "-Dio.netty.tryReflectionSetAccessible=true",
    "-XX:+UseG1GC",
    "-XX:-OmitStackTraceInFastThrow",
)


class LocalNeo4jError(SSGError):
    """The local Neo4j could not be built, started or stopped; the message says why and what to do."""


@dataclass(frozen=True)
class Instance:
    """A running (or last known) local instance."""

    data_dir: Path
    pid: int | None
    bolt_port: int
    running: bool

    @property
    def uri(self) -> str:
        return f"bolt://127.0.0.1:{self.bolt_port}"


def _classpath_file() -> Path:
    return LAUNCHER_DIR / "target" / "classpath.txt"


def build_launcher(*, quiet: bool = True) -> Path:
    """Resolve the Neo4j jars and compile the launcher (once; Maven caches the jars in ``~/.m2``).

    Returns:
        The class path file listing the resolved jars.
    """
    classes = LAUNCHER_DIR / "target" / "classes" / "ssg" / "Neo4jLauncher.class"
    source = LAUNCHER_DIR / "src" / "main" / "java" / "ssg" / "Neo4jLauncher.java"
    cp = _classpath_file()
    if cp.exists() and classes.exists() and classes.stat().st_mtime >= source.stat().st_mtime:
        return cp
    mvn = shutil.which("mvn")
    if mvn is None:
        raise LocalNeo4jError(
            "Maven (mvn) is not installed: install it (apt-get install maven) to fetch the Neo4j jars"
        )
    if shutil.which("java") is None:
        raise LocalNeo4jError(
            "Java 17 is not installed: install it (apt-get install openjdk-17-jre-headless)"
        )
    cmd = [mvn, "-B", "compile", "dependency:build-classpath", f"-Dmdep.outputFile={cp}"]
    if quiet:
        cmd.insert(1, "-q")
    proc = subprocess.run(cmd, cwd=LAUNCHER_DIR, capture_output=True, text=True, check=False)
    if proc.returncode != 0:
        tail = "\n".join((proc.stdout + proc.stderr).splitlines()[-20:])
        raise LocalNeo4jError(f"building the Neo4j launcher with Maven failed:\n{tail}")
    return cp


def _pid_file(data_dir: Path) -> Path:
    return data_dir / "neo4j.pid"


def _port_file(data_dir: Path) -> Path:
    return data_dir / "bolt.port"


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    # A zombie child still answers kill(0); look at its state.
    with contextlib.suppress(OSError):
        stat = Path(f"/proc/{pid}/stat").read_text()
        if stat.rsplit(")", 1)[1].split()[0] == "Z":
            return False
    return True


def _is_ours(pid: int) -> bool:
    try:
        cmdline = Path(f"/proc/{pid}/cmdline").read_bytes()
    except OSError:
        return _alive(pid)
    return _MAIN_CLASS.encode() in cmdline


def _port_open(port: int, host: str = "127.0.0.1") -> bool:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.settimeout(0.5)
        return s.connect_ex((host, port)) == 0


def status(data_dir: Path) -> Instance:
    """What runs for ``data_dir``: reads the pid file and checks the process is our launcher."""
    data_dir = data_dir.resolve()
    port = int(_port_file(data_dir).read_text()) if _port_file(data_dir).exists() else 7687
    pid = None
    if _pid_file(data_dir).exists():
        with contextlib.suppress(ValueError):
            pid = int(_pid_file(data_dir).read_text().strip())
    running = pid is not None and _alive(pid) and _is_ours(pid)
    return Instance(data_dir=data_dir, pid=pid, bolt_port=port, running=running)


def _write_conf(data_dir: Path, port: int, pagecache: str, auth: bool, tx_timeout: str) -> Path:
    conf = data_dir / "neo4j.conf"
    lines = [
        "# Written by `ssg neo4j start`; edit the settings of the service, not this file.",
        "server.bolt.enabled=true",
        f"server.bolt.listen_address=127.0.0.1:{port}",
        f"server.bolt.advertised_address=127.0.0.1:{port}",
        "server.bolt.tls_level=DISABLED",
        "server.http.enabled=false",
        "server.https.enabled=false",
        f"server.memory.pagecache.size={pagecache}",
        f"db.transaction.timeout={tx_timeout}",
        "db.memory.transaction.max=1g",
        "db.tx_log.rotation.retention_policy=256M size",
        f"dbms.security.auth_enabled={'true' if auth else 'false'}",
        "dbms.usage_report.enabled=false",
        f"server.directories.logs={data_dir / 'logs'}",
    ]
    conf.write_text("\n".join(lines) + "\n")
    return conf


def start(
    data_dir: Path,
    *,
    bolt_port: int = 7687,
    heap: str = "2g",
    pagecache: str = "2g",
    password: str | None = None,
    timeout_s: float = 120.0,
    tx_timeout: str = "60s",
) -> Instance:
    """Start the local Neo4j for ``data_dir`` in the background and wait until Bolt answers.

    Idempotent: an instance already running for this directory is returned as it is.

    Raises:
        LocalNeo4jError: Java or Maven missing, the port taken by another process, or no answer in time
            (the message includes the end of the log).
    """
    data_dir = data_dir.resolve()
    data_dir.mkdir(parents=True, exist_ok=True)
    current = status(data_dir)
    if current.running:
        if current.bolt_port != bolt_port:
            raise LocalNeo4jError(
                f"the local Neo4j of {data_dir} already runs on port {current.bolt_port}, not {bolt_port}; "
                f"stop it first with `ssg neo4j stop --data {data_dir}`"
            )
        _wait_for_bolt(current, timeout_s, log=data_dir / "neo4j.out")
        return current
    if current.pid is not None:
        # Stale pid file from a crash or a reboot: the process is gone (or is not ours).
        _pid_file(data_dir).unlink(missing_ok=True)
    if _port_open(bolt_port):
        raise LocalNeo4jError(
            f"port {bolt_port} on 127.0.0.1 is already in use by another process; "
            f"choose another with --bolt-port or stop that process"
        )
    cp_file = build_launcher()
    classpath = f"{LAUNCHER_DIR / 'target' / 'classes'}{os.pathsep}{cp_file.read_text().strip()}"
    conf = _write_conf(data_dir, bolt_port, pagecache, auth=bool(password), tx_timeout=tx_timeout)
    java = shutil.which("java")
    if java is None:
        raise LocalNeo4jError(
            "Java 17 is not installed: install it (apt-get install openjdk-17-jre-headless)"
        )
    cmd = [
        java,
        f"-Xms{heap}",
        f"-Xmx{heap}",
        *_JVM_OPENS,
        "-cp",
        classpath,
        _MAIN_CLASS,
        str(data_dir),
        str(conf),
    ]
    env = dict(os.environ)
    env.pop("SSG_LOCAL_NEO4J_PASSWORD", None)
    if password:
        env["SSG_LOCAL_NEO4J_PASSWORD"] = password
    log = data_dir / "neo4j.out"
    if log.exists():
        log.replace(data_dir / "neo4j.out.prev")
    with open(log, "wb") as out:
        proc = subprocess.Popen(
            cmd,
            stdout=out,
            stderr=subprocess.STDOUT,
            stdin=subprocess.DEVNULL,
            env=env,
            start_new_session=True,
        )
    _pid_file(data_dir).write_text(str(proc.pid))
    _port_file(data_dir).write_text(str(bolt_port))
    inst = Instance(data_dir=data_dir, pid=proc.pid, bolt_port=bolt_port, running=True)
    _wait_for_bolt(inst, timeout_s, log=log, proc=proc)
    return inst


def _wait_for_bolt(
    inst: Instance, timeout_s: float, *, log: Path, proc: subprocess.Popen[bytes] | None = None
) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if proc is not None and proc.poll() is not None:
            _pid_file(inst.data_dir).unlink(missing_ok=True)
            raise LocalNeo4jError(
                f"the local Neo4j exited with code {proc.returncode} while starting:\n{_tail(log)}"
            )
        if inst.pid is not None and not _alive(inst.pid):
            raise LocalNeo4jError(f"the local Neo4j (pid {inst.pid}) died while starting:\n{_tail(log)}")
        if _port_open(inst.bolt_port) and _ready(log):
            return
        time.sleep(0.25)
    raise LocalNeo4jError(
        f"the local Neo4j did not answer on {inst.uri} within {timeout_s:.0f} s:\n{_tail(log)}"
    )


def _ready(log: Path) -> bool:
    # The launcher prints this line after its first query succeeded; the port alone opens a little earlier.
    try:
        return b"ssg-neo4j ready" in log.read_bytes()[-200_000:]
    except OSError:
        return False


def _tail(path: Path, n: int = 25) -> str:
    try:
        return "\n".join(path.read_text(errors="replace").splitlines()[-n:])
    except OSError:
        return "(no log)"


def stop(data_dir: Path, *, timeout_s: float = 60.0) -> bool:
    """Stop the instance of ``data_dir`` cleanly (SIGTERM, then SIGKILL after ``timeout_s``).

    Returns:
        True when an instance was stopped, False when none was running (a stale pid file is removed).
    """
    inst = status(data_dir)
    if not inst.running or inst.pid is None:
        _pid_file(inst.data_dir).unlink(missing_ok=True)
        return False
    os.kill(inst.pid, signal.SIGTERM)
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline and _alive(inst.pid):
        time.sleep(0.2)
    if _alive(inst.pid):
        os.kill(inst.pid, signal.SIGKILL)
        while _alive(inst.pid):
            time.sleep(0.1)
    # Our start marker must not make a later start look ready before it is.
    with contextlib.suppress(OSError):
        log = inst.data_dir / "neo4j.out"
        log.rename(inst.data_dir / "neo4j.out.prev")
    _pid_file(inst.data_dir).unlink(missing_ok=True)
    return True


def kill(data_dir: Path) -> bool:
    """Kill the instance without a clean shutdown (tests of crash recovery use this)."""
    inst = status(data_dir)
    if not inst.running or inst.pid is None:
        return False
    os.kill(inst.pid, signal.SIGKILL)
    while _alive(inst.pid):
        time.sleep(0.05)
    with contextlib.suppress(OSError):
        (inst.data_dir / "neo4j.out").rename(inst.data_dir / "neo4j.out.prev")
    _pid_file(inst.data_dir).unlink(missing_ok=True)
    return True

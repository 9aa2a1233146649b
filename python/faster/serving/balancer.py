"""nginx in front of several policy-server replicas: its configuration, and a process that runs it.

One ``faster serve`` holds one model on one device; a fleet of robots talks to several, one per GPU
or machine, through one address. nginx (Debian's package) is the websocket reverse proxy:

- each robot's connection goes to the replica with the fewest open connections (``least_conn``);
- a replica that refuses the handshake (503: warming up, a failed warm-up, draining) or cannot be
  reached is skipped for the next one at once (``proxy_next_upstream error timeout http_502
  http_503``), and left out for ``fail_timeout`` seconds (nginx's passive health check);
- the token passes through (the ``Authorization`` header and ``?token=`` reach the replica as sent);
- ``/replicas/<i>/metrics``, ``/replicas/<i>/readyz`` and ``/replicas/<i>/healthz`` reach replica
  ``i`` itself (Prometheus scrapes each one), ``/balancer/healthz`` is nginx's own liveness.

Open-source nginx has no active health check, so :class:`Balancer` adds one: it asks every
replica's ``GET /readyz`` each ``check_interval`` seconds and marks those not ready ``down`` in
the upstream (a rewritten configuration and a graceful reload, which leaves open connections on
their replica). A replica thus gets no new robot from the moment it is not ready, whether or not
a handshake found it out first.

    balancer = Balancer(["127.0.0.1:8001", "127.0.0.1:8002"], port=8000).start()
    # robots connect to balancer.uri; balancer.stop() when done

``faster balance --replica 127.0.0.1:8001 --replica 127.0.0.1:8002 --port 8000`` runs the same
in the foreground; ``--print-config`` prints the configuration for a system nginx instead.
"""

from __future__ import annotations

import contextlib
import os
import shutil
import signal
import socket
import subprocess
import tempfile
import threading
import time
import urllib.error
import urllib.request
from collections.abc import Sequence
from pathlib import Path

from ..errors import InvalidArgumentError, ServerError

__all__ = ["Balancer", "nginx_config", "replica_ready"]

UPSTREAM = "faster_replicas"


def _check_replica(replica: str) -> str:
    host, sep, port = replica.rpartition(":")
    if not sep or not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise InvalidArgumentError(f"a replica is HOST:PORT, got {replica!r}")
    return replica


def nginx_config(
    replicas: Sequence[str],
    port: int,
    host: str = "127.0.0.1",
    prefix: str | Path | None = None,
    down: Sequence[int] = (),
    fail_timeout: float = 2.0,
    connect_timeout: float = 1.0,
) -> str:
    """The whole ``nginx.conf`` (see the module): listen on ``host:port``, proxy websockets to
    ``replicas`` (``HOST:PORT`` each), those at the indices in ``down`` marked down. ``prefix``:
    a folder for the pid file, the logs and the temporary files (None: the configuration is for
    a system nginx, whose own paths apply)."""
    replicas = [_check_replica(r) for r in replicas]
    if not replicas:
        raise InvalidArgumentError("the balancer needs at least one replica")
    if not 0 < port < 65536 or not fail_timeout > 0 or not connect_timeout > 0:
        raise InvalidArgumentError(f"need a port, fail_timeout > 0, connect_timeout > 0; got {port}, {fail_timeout}")
    if any(not 0 <= i < len(replicas) for i in down):
        raise InvalidArgumentError(f"down names replicas by index 0..{len(replicas) - 1}, got {list(down)}")
    top, paths = [], []
    if prefix is not None:
        p = Path(prefix)
        top = [f"pid {p / 'nginx.pid'};", f"error_log {p / 'error.log'} warn;"]
        if os.geteuid() == 0:  # the workers run as root too, so they can use the folder
            top.insert(0, "user root;")
        paths = [f"access_log {p / 'access.log'};"] + [
            f"{kind}_temp_path {p / kind};" for kind in ("client_body", "proxy", "fastcgi", "uwsgi", "scgi")
        ]
    servers = [
        f"server {r} max_fails=1 fail_timeout={fail_timeout:g}s{' down' if i in down else ''};"
        for i, r in enumerate(replicas)
    ]
    per_replica = []
    for i, r in enumerate(replicas):
        per_replica += [
            f"location ~ ^/replicas/{i}/(metrics|readyz|healthz)$ {{",
            f"    proxy_pass http://{r}/$1$is_args$args;",
            "}",
        ]
    lines = [
        "# nginx in front of faster serve replicas (written by faster.serving.balancer.nginx_config)",
        *top,
        "worker_processes 1;",
        "events { worker_connections 4096; }",
        "http {",
        *(f"    {line}" for line in paths),
        "    # a websocket handshake asks for the upgrade; anything else is plain HTTP",
        "    map $http_upgrade $connection_upgrade { default upgrade; '' close; }",
        f"    upstream {UPSTREAM} {{",
        "        least_conn;  # a new robot goes to the replica with the fewest open connections",
        *(f"        {line}" for line in servers),
        "    }",
        "    server {",
        f"        listen {host}:{port};",
        "        location / {",
        f"            proxy_pass http://{UPSTREAM};",
        "            proxy_http_version 1.1;",
        "            proxy_set_header Upgrade $http_upgrade;",
        "            proxy_set_header Connection $connection_upgrade;",
        "            proxy_set_header Host $host;",
        "            # refused (503: warming up, draining), down or unreachable: the next replica, at once",
        "            proxy_next_upstream error timeout http_502 http_503;",
        f"            proxy_connect_timeout {connect_timeout:g}s;",
        "            proxy_read_timeout 1h;  # a robot's connection stays open between requests",
        "            proxy_send_timeout 1h;",
        "            proxy_buffering off;  # each streamed action goes on the moment it arrives",
        "            tcp_nodelay on;",
        "        }",
        "        location = /balancer/healthz { return 200 'OK\\n'; }",
        *(f"        {line}" for line in per_replica),
        "    }",
        "}",
    ]
    return "\n".join(lines) + "\n"


def replica_ready(replica: str, timeout: float = 1.0) -> str | None:
    """None when the replica's ``GET /readyz`` answers 200; else why not (its 503 text, or the
    connection error)."""
    try:
        with urllib.request.urlopen(f"http://{_check_replica(replica)}/readyz", timeout=timeout):
            return None
    except urllib.error.HTTPError as exc:
        return f"{exc.code}: {exc.read().decode(errors='replace').strip()}"
    except OSError as exc:
        return f"unreachable: {exc}"


def _free_port(host: str) -> int:
    with socket.socket() as s:
        s.bind((host, 0))
        return s.getsockname()[1]


class Balancer:
    """nginx in front of ``replicas`` with the readiness check of the module; a context manager.

    ``port`` 0 picks a free one. ``directory``: where the configuration, pid and logs go (None:
    a temporary folder, removed by :meth:`stop`). ``ready``: the indices of the replicas the
    upstream routes to now; ``reloads``: how many times the readiness check has reloaded nginx."""

    def __init__(
        self,
        replicas: Sequence[str],
        port: int = 0,
        host: str = "127.0.0.1",
        directory: str | Path | None = None,
        check_interval: float = 0.25,
        fail_timeout: float = 2.0,
        nginx: str | None = None,
    ):
        self.replicas = [_check_replica(r) for r in replicas]
        if not check_interval > 0:
            raise InvalidArgumentError(f"check_interval must be > 0, got {check_interval}")
        self.nginx = nginx or shutil.which("nginx") or ("/usr/sbin/nginx" if Path("/usr/sbin/nginx").exists() else None)
        if self.nginx is None:
            raise ServerError("unreachable", "nginx is not installed (Debian: apt-get install nginx-light)")
        self.host, self.port = host, port or _free_port(host)
        self.check_interval, self.fail_timeout = check_interval, fail_timeout
        self._own_dir = directory is None
        self.directory = Path(tempfile.mkdtemp(prefix="faster-nginx-") if directory is None else directory)
        self.conf = self.directory / "nginx.conf"
        self.ready: set[int] = set()
        self.reloads = 0
        self.proc: subprocess.Popen | None = None
        self._stop = threading.Event()
        self._watcher: threading.Thread | None = None
        self._lock = threading.Lock()

    @property
    def uri(self) -> str:
        """``ws://host:port``: where robots connect."""
        return f"ws://{self.host}:{self.port}"

    @property
    def _healthz(self) -> str:
        return f"http://{self.host}:{self.port}/balancer/healthz"

    def _write(self, ready: set[int]) -> None:
        for kind in ("client_body", "proxy", "fastcgi", "uwsgi", "scgi"):
            (self.directory / kind).mkdir(parents=True, exist_ok=True)
        down = [i for i in range(len(self.replicas)) if i not in ready]
        if len(down) == len(self.replicas):  # none ready: let nginx try them all (each answers why)
            down = []
        text = nginx_config(
            self.replicas, self.port, self.host, prefix=self.directory, down=down, fail_timeout=self.fail_timeout
        )
        self.conf.write_text(text)

    def check(self) -> set[int]:
        """Asks every replica's readiness once; on a change, rewrites the upstream and reloads
        nginx gracefully (connections stay on their replica). Returns the ready indices."""
        ready = {i for i, r in enumerate(self.replicas) if replica_ready(r, timeout=self.check_interval) is None}
        with self._lock:
            if ready != self.ready and self.proc is not None and self.proc.poll() is None:
                self._write(ready)
                self.proc.send_signal(signal.SIGHUP)  # nginx re-reads its configuration
                self.reloads += 1
            self.ready = ready
        return ready

    def start(self, timeout: float = 10.0) -> Balancer:
        """Starts nginx (in the foreground of its own process) and the readiness check; returns
        once nginx answers on its port."""
        self.ready = {i for i, r in enumerate(self.replicas) if replica_ready(r) is None}
        self._write(self.ready)
        test = subprocess.run(
            [self.nginx, "-t", "-q", "-p", str(self.directory), "-c", str(self.conf)], capture_output=True, text=True
        )
        if test.returncode != 0:
            raise ServerError("internal", f"nginx refused its configuration {self.conf}: {test.stderr.strip()}")
        self.proc = subprocess.Popen(
            [self.nginx, "-p", str(self.directory), "-c", str(self.conf), "-g", "daemon off;"],
            stdout=subprocess.DEVNULL,
            stderr=subprocess.PIPE,
            text=True,
        )
        deadline = time.monotonic() + timeout
        while True:
            with contextlib.suppress(OSError), urllib.request.urlopen(self._healthz, timeout=1):
                break
            if self.proc.poll() is not None or time.monotonic() > deadline:
                err = self.proc.stderr.read() if self.proc.poll() is not None else "no answer"
                self.stop()
                raise ServerError("unreachable", f"nginx did not start on {self.host}:{self.port}: {err.strip()}")
            time.sleep(0.02)
        self._stop.clear()
        self._watcher = threading.Thread(target=self._watch, name="faster-balancer", daemon=True)
        self._watcher.start()
        return self

    def _watch(self) -> None:
        while not self._stop.wait(self.check_interval):
            self.check()

    def wait_ready(self, indices: Sequence[int], timeout: float = 60.0) -> None:
        """Waits until the upstream routes to every replica in ``indices``."""
        deadline = time.monotonic() + timeout
        while not set(indices) <= self.ready:
            if time.monotonic() > deadline:
                raise ServerError("unreachable", f"replicas {sorted(set(indices) - self.ready)} not ready in time")
            time.sleep(0.02)

    def stop(self) -> None:
        """Stops the readiness check and nginx (a fast shutdown: SIGTERM)."""
        self._stop.set()
        if self._watcher is not None:
            self._watcher.join(5)
            self._watcher = None
        if self.proc is not None and self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(5)
        if self._own_dir:
            shutil.rmtree(self.directory, ignore_errors=True)

    def __enter__(self) -> Balancer:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

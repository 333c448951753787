"""The NEXUS hub: nats-server processes configured for pinfactory devices and policy servers.

A hub lives in one state directory (``[hub] dir`` of ``hub.toml``)::

    users.json          who may connect: devices, and policy servers with their policy
    seeds/NAME.nk       the NKey seed of each user (give it to that device or server only)
    tls/ca.pem ...      a self-signed CA and the hub's certificate (``tls = true``)
    node-N.conf         the nats-server config of node N, written on every start
    logs/node-N.log     what node N wrote

The directory is created 0700 (one owned by another user, or that others may read or
change, is refused in one line) and every seed, config and the registry is written 0600
from its creation; a seed with group or world bits is refused on read.

Every user authenticates with its own NKey (Ed25519 nonce signing, done by nats-server).
A device may publish only to ``pinfactory.*.<device>`` and subscribe only to
``_INBOX.<device>.>``; a policy server of policy P may subscribe only to
``pinfactory.P.*`` (in its queue group) and publish only to ``_INBOX.*.P.>`` (the inboxes
of devices talking to P). ``nodes > 1`` starts a cluster of that many nodes on this machine,
joined by routes on loopback that authenticate with a shared secret (``route.secret``, 0600)
and, with ``tls = true``, run TLS checked against the hub's CA. The HTTP monitoring endpoint
(which lists every connection and subscription) is off unless ``monitor = true``.
Every node is started with a parent-death signal, so none outlives the process that
started it.
"""

from __future__ import annotations

import json
import os
import secrets
import shutil
import signal
import socket
import subprocess
import time
import urllib.request
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from bridge.nats_transport import (
    INBOX_ROOT,
    SUBJECT_ROOT,
    check_name,
    policy_inboxes,
    queue_group,
    serve_subject,
)
from bridge.secure_files import ensure_private_dir, read_private, write_private
from device.schema import Bool, Int, List, Schema, Str, load, setting, table_of
from trainer.library.procs import die_with_parent

NATS_SERVER_PATHS = ("/usr/sbin/nats-server", "/usr/bin/nats-server")
HUB_USER = "hub"
"""The hub's own user (allowed nothing); it keeps the user list non-empty."""
ROUTE_USER = "pinfactory-route"
"""The user name nodes of one hub authenticate their routes with (password: route.secret)."""
ROUTE_SECRET = "route.secret"
"""The routes' shared password, in the state directory (0600, made on first use)."""
REDACTED = "<redacted>"


@dataclass
class HubConfig:
    """The hub: where it keeps its state, where it listens, TLS, how many nodes."""

    dir: str = setting("nexus", Str(min_len=1), "state directory: users, NKey seeds, "
                       "certificates, node configs and logs")
    host: str = setting("127.0.0.1", Str(min_len=1), "address the nodes listen on")
    port: int = setting(4222, Int(0, 65535), "client port of node 0 (node N: port + N); "
                        "0: any free port")
    cluster_port: int = setting(6222, Int(0, 65535), "route port of node 0 (node N: + N); "
                                "0: any free port")
    monitor: bool = setting(False, Bool(), "serve nats-server's HTTP monitoring on "
                            "127.0.0.1:monitor_port; off by default: it shows every "
                            "connection and subscription (devices' inboxes) to any local user")
    monitor_port: int = setting(8222, Int(0, 65535), "HTTP monitoring port of node 0 "
                                "(node N: + N), with monitor = true; 0: any free port")
    nodes: int = setting(1, Int(1, 9), "nodes of the cluster on this machine")
    tls: bool = setting(False, Bool(), "TLS for every client connection (a self-signed CA "
                        "and certificate are made in dir/tls on first start)")
    hostnames: list = setting(["localhost"], List(Str(min_len=1)),
                              "names the TLS certificate is valid for (besides host)")


@dataclass
class HubFile:
    """``hub.toml``: the one table ``[hub]``."""

    hub: HubConfig = setting(kind=table_of(HubConfig), factory=HubConfig)


HUB_SCHEMA = Schema("nexus", table_of(HubFile, "`hub.toml`: one table, `[hub]`."),
                    "`pinfactory nexus ... --config hub.toml`: the NEXUS hub (docs/nexus.md).")


def load_hub_config(path: str | os.PathLike[str] | None) -> HubConfig:
    """``[hub]`` of ``path`` (checked; ``dir`` relative to the file), or the defaults when
    ``path`` is None (``./nexus``)."""
    if path is None:
        return HubConfig()
    hub = load(HUB_SCHEMA, path).hub
    hub.dir = str(Path(path).parent / hub.dir)  # relative to the file (an absolute dir stays)
    return hub


def nats_server_binary() -> str:
    """The nats-server executable, or RuntimeError saying how to install it."""
    found = shutil.which("nats-server") or next(
        (p for p in NATS_SERVER_PATHS if os.access(p, os.X_OK)), None)
    if found is None:
        raise RuntimeError("nats-server not found: install the Debian package "
                           "(apt-get install nats-server, see scripts/setup.sh)")
    return found


def new_seed() -> tuple[str, str]:
    """A fresh NKey user: (seed, public key)."""
    import nkeys

    seed = nkeys.encode_seed(os.urandom(32), nkeys.PREFIX_BYTE_USER)
    return seed.decode(), nkeys.from_seed(bytearray(seed)).public_key.decode()


def _write_private(path: Path, text: str) -> None:
    """``text`` to ``path`` (replaced whole), 0600 from its creation, in a 0700 directory."""
    path.parent.mkdir(mode=0o700, parents=True, exist_ok=True)
    write_private(path, text, overwrite=True)


def free_port(host: str = "127.0.0.1") -> int:
    """A TCP port free on ``host`` now."""
    with socket.socket() as s:
        s.bind((host, 0))
        return s.getsockname()[1]


@dataclass
class Registry:
    """Who may connect to the hub (``users.json``)."""

    path: Path
    devices: dict[str, str] = field(default_factory=dict)
    servers: dict[str, dict[str, str]] = field(default_factory=dict)

    @classmethod
    def load(cls, path: Path) -> Registry:
        if not path.exists():
            return cls(path)
        data = json.loads(path.read_text())
        return cls(path, dict(data.get("devices", {})), dict(data.get("servers", {})))

    def save(self) -> None:
        _write_private(self.path, json.dumps({"devices": self.devices, "servers": self.servers},
                                             indent=2) + "\n")

    def users(self) -> list[dict[str, Any]]:
        """The nats-server ``authorization.users`` entries."""
        users = []
        for name, public in sorted(self.devices.items()):
            users.append({"nkey": public, "permissions": {
                "publish": {"allow": [f"{SUBJECT_ROOT}.*.{name}"]},
                "subscribe": {"allow": [f"{INBOX_ROOT}.{name}.>"]}}})
        for _name, entry in sorted(self.servers.items()):
            policy = entry["policy"]
            users.append({"nkey": entry["public"], "permissions": {
                "publish": {"allow": [policy_inboxes(policy)]},
                "subscribe": {"allow": [f"{serve_subject(policy)} {queue_group(policy)}"]}}})
        return users


class Hub:
    """The hub of one state directory: its users, and its nats-server nodes when started."""

    def __init__(self, config: HubConfig,
                 wrap: Callable[[list[str]], list[str]] | None = None) -> None:
        """``wrap`` rewrites each node's command line (e.g. to run it in a network
        namespace); a wrapped node is ready when its log says so (no HTTP check)."""
        self.config = config
        self.dir = ensure_private_dir(config.dir, what="hub state directory")
        self.wrap = wrap
        self.registry = Registry.load(self.dir / "users.json")
        self.nodes: list[dict[str, Any]] = []
        self._procs: list[subprocess.Popen] = []

    # --- users ------------------------------------------------------------------------
    def seed_path(self, name: str) -> Path:
        return self.dir / "seeds" / f"{name}.nk"

    def _new_user(self, name: str, force: bool) -> tuple[str, Path]:
        check_name(name, "name")
        if name == HUB_USER:
            raise ValueError(f"name = {name!r}: reserved for the hub itself")
        if not force and (name in self.registry.devices or name in self.registry.servers):
            raise FileExistsError(f"user {name!r} exists in {self.registry.path}; "
                                  "--force replaces its key")
        self.registry.devices.pop(name, None)
        self.registry.servers.pop(name, None)
        seed, public = new_seed()
        path = self.seed_path(name)
        _write_private(path, seed + "\n")
        return public, path

    def add_device(self, name: str, *, force: bool = False) -> Path:
        """Register device ``name``; returns its new NKey seed file."""
        return self.add_devices([name], force=force)[name]

    def add_devices(self, names: list[str], *, force: bool = False) -> dict[str, Path]:
        """Register many devices at once (one config reload); their seed files by name."""
        paths = {}
        for name in names:
            public, paths[name] = self._new_user(name, force)
            self.registry.devices[name] = public
        self.registry.save()
        self.reload()
        return paths

    def add_server(self, name: str, policy: str, *, force: bool = False) -> Path:
        """Register a policy server ``name`` of ``policy``; returns its NKey seed file."""
        check_name(policy, "policy")
        public, path = self._new_user(name, force)
        self.registry.servers[name] = {"public": public, "policy": policy}
        self.registry.save()
        self.reload()
        return path

    def _hub_user(self) -> dict[str, Any]:
        path = self.seed_path(HUB_USER)
        if not path.exists():
            seed, _ = new_seed()
            _write_private(path, seed + "\n")
        import nkeys

        seed = read_private(path, what="NKey seed").strip()
        public = nkeys.from_seed(bytearray(seed)).public_key
        return {"nkey": public.decode(),
                "permissions": {"publish": {"deny": [">"]}, "subscribe": {"deny": [">"]}}}

    def route_secret(self) -> str:
        """The password the nodes' routes authenticate with (made on first use, 0600)."""
        path = self.dir / ROUTE_SECRET
        if not path.exists():
            _write_private(path, secrets.token_urlsafe(32) + "\n")
        return read_private(path, what="route secret").decode().strip()

    # --- TLS --------------------------------------------------------------------------
    @property
    def ca_file(self) -> Path | None:
        """The CA clients trust (``tls = true``), else None."""
        return self.dir / "tls" / "ca.pem" if self.config.tls else None

    def ensure_certificates(self) -> Path:
        """Make the CA and the hub certificate with ``openssl`` unless they exist."""
        tls = self.dir / "tls"
        cert = tls / "hub.pem"
        if cert.exists() and (tls / "hub.key").exists() and (tls / "ca.pem").exists():
            return tls
        tls.mkdir(mode=0o700, exist_ok=True)
        openssl = shutil.which("openssl")
        if openssl is None:
            raise RuntimeError("tls = true needs the openssl command (apt-get install openssl)")
        names = [f"DNS:{n}" for n in self.config.hostnames]
        host = self.config.host
        names.append(f"IP:{host}" if host.replace(".", "").isdigit() or ":" in host
                     else f"DNS:{host}")
        if "IP:127.0.0.1" not in names:
            names.append("IP:127.0.0.1")
        (tls / "san.ext").write_text(f"subjectAltName={','.join(names)}\n")
        ec = ["-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1", "-nodes"]
        steps = [
            [openssl, "req", "-x509", *ec, "-days", "3650", "-subj", "/CN=pinfactory nexus CA",
             "-keyout", "ca.key", "-out", "ca.pem"],
            [openssl, "req", *ec, "-subj", "/CN=pinfactory nexus", "-keyout", "hub.key",
             "-out", "hub.csr"],
            [openssl, "x509", "-req", "-in", "hub.csr", "-CA", "ca.pem", "-CAkey", "ca.key",
             "-CAcreateserial", "-days", "825", "-extfile", "san.ext", "-out", "hub.pem"],
        ]
        for argv in steps:
            # umask 077: the keys openssl writes are never readable by others, not chmodded
            proc = subprocess.run(argv, cwd=tls, capture_output=True, text=True, umask=0o077)
            if proc.returncode != 0:
                raise RuntimeError(f"openssl {argv[1]} failed: {proc.stderr.strip()[-300:]}")
        return tls

    # --- nodes ------------------------------------------------------------------------
    def _ports(self) -> list[dict[str, int]]:
        c = self.config
        taken: set[int] = set()

        def port(base: int, i: int) -> int:
            if base:
                return base + i
            while True:  # the kernel may hand the same free port out twice in a row
                chosen = free_port(c.host)
                if chosen not in taken:
                    taken.add(chosen)
                    return chosen

        return [{"client": port(c.port, i),
                 "cluster": port(c.cluster_port, i) if c.nodes > 1 else None,
                 "monitor": port(c.monitor_port, i) if c.monitor else None}
                for i in range(c.nodes)]

    def node_config(self, i: int, ports: list[dict[str, Any]], *,
                    redact: bool = False) -> dict[str, Any]:
        """The nats-server config of node ``i`` (written as JSON, which nats-server reads).

        ``redact`` hides the route secret (for showing the config)."""
        c = self.config
        conf: dict[str, Any] = {
            "server_name": f"pinfactory-nexus-{i}",
            "listen": f"{c.host}:{ports[i]['client']}",
            "authorization": {"users": [self._hub_user(), *self.registry.users()]},
            "max_payload": 8 * 1024 * 1024,
        }
        if c.monitor:
            conf["http"] = f"127.0.0.1:{ports[i]['monitor']}"
        tls = self.ensure_certificates() if c.tls else None
        if tls is not None:
            conf["tls"] = {"cert_file": str((tls / "hub.pem").resolve()),
                           "key_file": str((tls / "hub.key").resolve()), "timeout": 5}
        if c.nodes > 1:
            secret = REDACTED if redact else self.route_secret()
            conf["cluster"] = {
                "name": "pinfactory-nexus", "listen": f"127.0.0.1:{ports[i]['cluster']}",
                # every route, both ways, authenticates: no local process joins as a node
                "authorization": {"user": ROUTE_USER, "password": secret, "timeout": 2},
                "routes": [f"nats-route://{ROUTE_USER}:{secret}@127.0.0.1:{p['cluster']}"
                           for j, p in enumerate(ports) if j != i]}
            if tls is not None:
                # nats-server always verifies route certificates: each node presents the hub
                # certificate, checked against the hub's CA, both ways
                conf["cluster"]["tls"] = {"cert_file": str((tls / "hub.pem").resolve()),
                                          "key_file": str((tls / "hub.key").resolve()),
                                          "ca_file": str((tls / "ca.pem").resolve()),
                                          "timeout": 5}
        return conf

    def _write_configs(self) -> list[Path]:
        paths = []
        for i in range(len(self.nodes)):
            path = self.dir / f"node-{i}.conf"
            _write_private(path, json.dumps(self.node_config(i, self._node_ports), indent=2))
            paths.append(path)
        return paths

    @property
    def urls(self) -> list[str]:
        """The client URL of every node (``tls://`` with TLS)."""
        scheme = "tls" if self.config.tls else "nats"
        host = self.config.host if self.config.host not in ("0.0.0.0", "::") else "127.0.0.1"
        return [f"{scheme}://{host}:{n['client']}" for n in self.nodes]

    @property
    def url(self) -> str:
        """Every node's URL, comma-separated (what ``--nexus`` and ``hub`` take)."""
        return ",".join(self.urls)

    @property
    def running(self) -> bool:
        return any(p.poll() is None for p in self._procs)

    def start(self, timeout_s: float = 15.0) -> Hub:
        """Start every node and wait until each is healthy and the routes are up."""
        if self._procs:
            raise RuntimeError("hub already started")
        binary = nats_server_binary()
        self._node_ports = self._ports()
        self.nodes = [{"index": i, **p} for i, p in enumerate(self._node_ports)]
        (self.dir / "logs").mkdir(mode=0o700, exist_ok=True)
        try:
            for i, path in enumerate(self._write_configs()):
                log = open(self.dir / "logs" / f"node-{i}.log", "wb")
                try:
                    argv = [binary, "-c", str(path)]
                    if self.wrap is not None:
                        argv = self.wrap(argv)
                    proc = subprocess.Popen(argv, stdin=subprocess.DEVNULL,
                                            stdout=log, stderr=log, preexec_fn=die_with_parent)
                finally:
                    log.close()
                self._procs.append(proc)
                self.nodes[i]["pid"] = proc.pid
            self._wait_ready(timeout_s)
        except BaseException:
            self.stop()
            raise
        return self

    def _wait_ready(self, timeout_s: float) -> None:
        deadline = time.monotonic() + timeout_s
        routes = self.config.nodes - 1
        for i, node in enumerate(self.nodes):
            while True:
                proc = self._procs[i]
                if proc.poll() is not None:
                    raise RuntimeError(f"nats-server node {i} exited (status {proc.returncode})"
                                       f" before it was ready: {self.log_tail(i)}")
                if self.wrap is not None:
                    if "Server is ready" in self.log_tail(i, 50):
                        break
                elif not self.config.monitor:
                    if self._ready_in_log(i, routes):
                        break
                else:
                    status = _get_json(f"http://127.0.0.1:{node['monitor']}/routez")
                    if status is not None and status.get("num_routes", 0) >= routes:
                        break
                if time.monotonic() > deadline:
                    raise RuntimeError(f"nats-server node {i} not ready within {timeout_s:g} s: "
                                       f"{self.log_tail(i)}")
                time.sleep(0.05)

    def _ready_in_log(self, i: int, routes: int) -> bool:
        """Node ``i``'s log says it is ready and has had ``routes`` routes created."""
        path = self.dir / "logs" / f"node-{i}.log"
        text = path.read_text(errors="replace") if path.exists() else ""
        return "Server is ready" in text and text.count("Route connection created") >= routes

    def log_tail(self, i: int, lines: int = 5) -> str:
        path = self.dir / "logs" / f"node-{i}.log"
        text = path.read_text(errors="replace") if path.exists() else ""
        return " | ".join(text.strip().splitlines()[-lines:]) or "(no log output)"

    def reload(self) -> None:
        """Rewrite the node configs and make running nodes read them (new users)."""
        if not self.running:
            return
        self._write_configs()
        for proc in self._procs:
            if proc.poll() is None:
                proc.send_signal(signal.SIGHUP)
        time.sleep(0.2)

    def kill_node(self, i: int) -> None:
        """SIGKILL node ``i`` (tests of a node failing)."""
        proc = self._procs[i]
        if proc.poll() is None:
            proc.kill()
            proc.wait()

    def stop(self, grace_s: float = 5.0) -> None:
        """Stop every node: SIGTERM, then SIGKILL after ``grace_s``."""
        for proc in self._procs:
            if proc.poll() is None:
                proc.terminate()
        for proc in self._procs:
            try:
                proc.wait(grace_s)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
        self._procs = []

    def ready_record(self) -> dict[str, Any]:
        """The one JSON line ``nexus start`` prints once every node is ready."""
        return {"event": "ready", "hub": str(self.dir), "url": self.url, "urls": self.urls,
                "tls": self.config.tls,
                "ca_file": str(self.ca_file) if self.ca_file is not None else None,
                "nodes": [{k: n[k] for k in ("index", "client", "cluster", "monitor", "pid")}
                          for n in self.nodes],
                "devices": sorted(self.registry.devices),
                "servers": {k: v["policy"] for k, v in sorted(self.registry.servers.items())}}

    def __enter__(self) -> Hub:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()


def _get_json(url: str) -> dict[str, Any] | None:
    try:
        with urllib.request.urlopen(url, timeout=0.5) as response:
            return json.loads(response.read())
    except (OSError, ValueError):
        return None

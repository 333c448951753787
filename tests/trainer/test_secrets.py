"""State and secrets (issue 27, findings 1, 3 and 6; docs/security.md): each attack as an
unprivileged local user (uid 65534 through ``setpriv``) against what root started.

- the console token is in no log, and ``STATE/host.log`` is unreadable by others;
- a state directory another user made first is refused, as is one others may change;
- every secret (key store, device key, ready.json, sockets, NKey seeds) is 0600 from its
  creation, even under umask 0, and is never chmodded after the write;
- a key store, device key or seed with group or world bits is refused in one line, and
  accepted with ``--insecure-permissions``.
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import socket
import stat
import subprocess
import sys
import tempfile
from collections.abc import Iterator
from pathlib import Path

import pytest

from bridge import KeyStore, generate_key
from device.command_line import main
from tests.trainer.host_support import host_cli

NOBODY = 65534
SETPRIV = shutil.which("setpriv")
pytestmark = pytest.mark.skipif(os.geteuid() != 0 or SETPRIV is None,
                                reason="the attacks run as uid 65534: needs root and setpriv "
                                       "(util-linux)")


def _as_nobody(*argv: str) -> subprocess.CompletedProcess:
    """``argv`` run as uid/gid 65534 with no supplementary groups."""
    return subprocess.run([SETPRIV, f"--reuid={NOBODY}", f"--regid={NOBODY}", "--clear-groups",
                           *argv], capture_output=True, text=True, timeout=30)


def _host(*argv: str, umask: int = 0o022) -> subprocess.CompletedProcess:
    return host_cli(*argv, umask=umask)


def _mode(path: Path) -> int:
    return stat.S_IMODE(os.lstat(path).st_mode)


@pytest.fixture()
def shared_dir() -> Iterator[Path]:
    """A directory under /tmp that uid 65534 can reach (pytest's tmp_path is 0700)."""
    d = Path(tempfile.mkdtemp(prefix="pinfactory-secrets-", dir="/tmp"))
    d.chmod(0o755)
    try:
        yield d
    finally:
        shutil.rmtree(d, ignore_errors=True)


@contextlib.contextmanager
def _daemon(state: Path, umask: int = 0o022) -> Iterator[subprocess.CompletedProcess]:
    started = _host("start", "--state-dir", str(state), "--no-console", umask=umask)
    try:
        yield started
    finally:
        if (state / "control.sock").exists():
            _host("stop", "--state-dir", str(state))
        with contextlib.suppress(OSError, ValueError, KeyError):
            os.kill(json.loads((state / "ready.json").read_text())["pid"], 9)


def test_finding_1_the_console_token_is_in_no_log_and_others_cannot_read_the_state(
        shared_dir):
    state = shared_dir / "state"
    with _daemon(state) as started:
        assert started.returncode == 0, started.stderr
        token = json.loads(started.stdout.splitlines()[0])["token"]  # the operator's terminal
        assert token and token in (state / "ready.json").read_text()
        log = state / "host.log"
        assert token not in log.read_text(), "the token was written to host.log"
        assert _mode(log) == 0o600 and _mode(state) == 0o700
        attack = _as_nobody("cat", str(log))
        assert attack.returncode != 0 and token not in attack.stdout
        listing = _as_nobody("ls", str(state))
        assert listing.returncode != 0, "another user can list the state directory"
        for name in ("ready.json", "host.log", "control.sock", "router.sock"):
            assert token not in _as_nobody("cat", str(state / name)).stdout


def test_finding_3_a_state_directory_another_user_made_first_is_refused(shared_dir):
    shared_dir.chmod(0o1777)  # like /tmp, where docs/host.md puts it
    state = shared_dir / "host"
    made = _as_nobody("mkdir", "-m", "0777", str(state), str(state / "services"))
    assert made.returncode == 0, made.stderr
    with _daemon(state) as started:
        assert started.returncode == 2, "the daemon ran from another user's directory"
        lines = started.stderr.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith("pinfactory host start: error: ")
        assert f"state directory {state} is owned by uid {NOBODY}" in lines[0]
    assert sorted(p.name for p in state.iterdir()) == ["services"]  # nothing written there


def test_finding_3_a_state_directory_others_may_change_or_below_theirs_is_refused(
        shared_dir):
    open_dir = shared_dir / "open"
    open_dir.mkdir()
    open_dir.chmod(0o777)  # ours, but any user may swap services/NAME.json in it
    with _daemon(open_dir) as started:
        assert started.returncode == 2
        assert f"{open_dir} has mode 0777" in started.stderr
        assert "chmod 700" in started.stderr and started.stderr.count("\n") == 1
    theirs = shared_dir / "theirs"
    theirs.mkdir()
    os.chown(theirs, NOBODY, NOBODY)  # they may rename our directory away and put theirs
    with _daemon(theirs / "state") as started:
        assert started.returncode == 2
        assert f"its parent {theirs} (owner uid {NOBODY}" in started.stderr


def test_finding_6_the_daemons_secrets_and_sockets_are_0600_under_umask_0(shared_dir):
    state = shared_dir / "state"
    with _daemon(state, umask=0) as started:
        assert started.returncode == 0, started.stderr
        assert _mode(state) == 0o700
        for sub in ("logs", "metrics", "services"):
            assert _mode(state / sub) == 0o700
        for name in ("ready.json", "host.log", "control.sock", "router.sock"):
            assert _mode(state / name) == 0o600, name
        # a member of the daemon's group or anyone else cannot claim a service name
        state.chmod(0o711)  # even with the directory opened for traversal
        try:
            attack = _as_nobody(sys.executable, "-c", (
                "import socket, sys\n"
                "s = socket.socket(socket.AF_UNIX)\n"
                f"s.connect({str(state / 'router.sock')!r})\n"))
            assert attack.returncode != 0 and "Permission denied" in attack.stderr
        finally:
            state.chmod(0o700)


@pytest.fixture()
def audited() -> Iterator[list[tuple[str, tuple]]]:
    """Every open and chmod this process makes while the test runs (``sys.addaudithook``:
    no monkeypatching, the real calls are recorded)."""
    events: list[tuple[str, tuple]] = []
    _AUDIT.append(events)
    old = os.umask(0)
    try:
        yield events
    finally:
        os.umask(old)
        _AUDIT.remove(events)


_AUDIT: list[list[tuple[str, tuple]]] = []


def _hook(event: str, args: tuple) -> None:
    if _AUDIT and event in ("open", "os.chmod"):
        _AUDIT[-1].append((event, args))


sys.addaudithook(_hook)


def _secret_events(events: list[tuple[str, tuple]], folder: Path) -> list[tuple[str, tuple]]:
    def inside(target: object) -> bool:
        return isinstance(target, str | bytes | os.PathLike) and \
            Path(os.fsdecode(target)).parent == folder

    return [(e, a) for e, a in events if (e == "os.chmod" or inside(a[0]))
            and (e != "open" or inside(a[0]))]


def test_finding_6_key_files_are_created_exclusive_0600_and_never_chmodded(
        tmp_path, audited, capsys):
    store, device = tmp_path / "keys.json", tmp_path / "device.key"
    assert main(["keys", "new", "--device", "pi-01", "--out", str(store),
                 "--device-key-file", str(device)]) == 0
    assert main(["keys", "new", "--device", "pi-02", "--out", str(store),
                 "--device-key-file", str(device), "--force"]) == 0
    events = _secret_events(audited, tmp_path)
    assert not [a for e, a in events if e == "os.chmod"], "a secret was chmodded after its write"
    writes = [a for e, a in events if e == "open" and a[2] & (os.O_WRONLY | os.O_RDWR)]
    assert len(writes) == 4, writes
    assert all(a[2] & os.O_CREAT and a[2] & os.O_EXCL for a in writes), writes
    for path in (store, device):
        assert _mode(path) == 0o600  # under umask 0: exactly the mode asked at creation
    KeyStore({"pi-03": generate_key()}).save(tmp_path / "other.toml")
    assert _mode(tmp_path / "other.toml") == 0o600
    capsys.readouterr()


def test_finding_6_the_hubs_seeds_are_0600_and_a_readable_hub_seed_is_refused(tmp_path):
    pytest.importorskip("nkeys")
    from trainer.services.nexus.hub import HUB_USER, Hub, HubConfig

    ports = [{"client": 1, "cluster": 2, "monitor": 3}]
    old = os.umask(0)
    try:
        hub = Hub(HubConfig(dir=str(tmp_path / "hub"), port=0, cluster_port=0, monitor_port=0))
        seed = hub.add_device("pi-01")
        hub.node_config(0, ports)  # makes the hub's own seed
    finally:
        os.umask(old)
    assert _mode(tmp_path / "hub") == 0o700 and _mode(seed.parent) == 0o700
    assert _mode(seed) == 0o600 and _mode(hub.seed_path(HUB_USER)) == 0o600
    assert _mode(hub.registry.path) == 0o600
    hub.seed_path(HUB_USER).chmod(0o644)
    with pytest.raises(PermissionError, match=r"NKey seed .*hub\.nk has mode 0644.*chmod 600"):
        hub.node_config(0, ports)


def test_finding_6_a_hub_directory_another_user_made_is_refused(shared_dir):
    from trainer.services.nexus.hub import Hub, HubConfig

    shared_dir.chmod(0o1777)
    assert _as_nobody("mkdir", str(shared_dir / "hub")).returncode == 0
    with pytest.raises(PermissionError, match=f"hub state directory .* owned by uid {NOBODY}"):
        Hub(HubConfig(dir=str(shared_dir / "hub")))


def _readable_key_store(tmp_path: Path) -> Path:
    path = tmp_path / "keys.json"
    path.write_text(json.dumps({"devices": {"pi-01": generate_key().hex()}}))
    path.chmod(0o644)
    return path


def test_finding_6_a_key_store_others_may_read_is_refused_unless_insecure(tmp_path, capsys):
    from tests.trainer.graph_helpers import GRAPH

    keys = _readable_key_store(tmp_path)
    with pytest.raises(PermissionError) as info:
        KeyStore.load(keys)
    assert str(info.value).count("\n") == 0 and "0644" in str(info.value)
    assert set(KeyStore.load(keys, insecure_permissions=True)) == {"pi-01"}
    graph = tmp_path / "graph.toml"
    graph.write_text(GRAPH)
    base = ["serve", str(graph), "--handler", "graph", "--units", "r", "--keys", str(keys)]
    assert main(base) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and f"key store {keys} has mode 0644" in err
    assert f"chmod 600 {keys}" in err
    # accepted with the flag: serving goes on to the next step (a port in use here)
    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        port = busy.getsockname()[1]
        assert main([*base, "--insecure-permissions", "--port", str(port)]) == 2
    err = capsys.readouterr().err
    assert "0644" not in err.splitlines()[-1] and f"port {port} is already in use" in err


def test_finding_6_a_device_key_others_may_read_is_refused_unless_insecure(tmp_path):
    from device.config import DeviceConfig

    key_file = tmp_path / "device.key"
    key_file.write_text(generate_key().hex() + "\n")
    key_file.chmod(0o640)
    cfg = DeviceConfig()
    cfg.server.key_file = str(key_file)
    with pytest.raises(PermissionError, match=rf"\[server\] key_file {key_file} has mode 0640"):
        cfg.key()
    assert len(cfg.key(insecure_permissions=True)) == 32
    key_file.chmod(0o600)
    assert len(cfg.key()) == 32


def test_finding_6_an_nkey_seed_others_may_read_is_refused_unless_insecure(tmp_path, capsys):
    pytest.importorskip("nats")
    from tests.trainer.graph_helpers import GRAPH
    from trainer.services.nexus.hub import free_port, new_seed

    seed = tmp_path / "desk.nk"
    seed.write_text(new_seed()[0] + "\n")
    seed.chmod(0o644)
    graph = tmp_path / "graph.toml"
    graph.write_text(GRAPH)
    base = ["serve", str(graph), "--handler", "graph", "--units", "r", "--nexus",
            f"nats://127.0.0.1:{free_port()}", "--nexus-seed", str(seed)]
    assert main(base) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and f"NKey seed file {seed} has mode 0644" in err
    assert main([*base, "--insecure-permissions"]) == 2
    assert "unreachable as 'server-default'" in capsys.readouterr().err

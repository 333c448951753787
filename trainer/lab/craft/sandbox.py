"""Run untrusted environment code in a child process with time and memory limits and an audit
hook that refuses network, process, ctypes and filesystem access outside its folder.

One `Sandbox` is a warmed fork server: a long-lived child of this process (started with
``python -c``, so it has no threads and none of the caller's state) that imports numpy,
gymnasium and the checks once, then forks one short-lived worker per job. The worker

1. makes itself a process group, points its stdin/stdout/stderr at ``/dev/null`` and changes
   into the candidate's folder;
2. sets its limits with ``resource.setrlimit``: ``RLIMIT_CPU`` (``Limits.cpu_s`` of CPU for
   the whole job; SIGXCPU, then SIGKILL a second later), ``RLIMIT_AS`` (its address space may
   grow by ``Limits.memory_mb`` beyond what the server had mapped; a larger allocation fails
   with MemoryError), ``RLIMIT_FSIZE`` 0 (no regular file can grow, whatever writes it) and
   ``RLIMIT_CORE`` 0;
3. installs the audit hook (`install_audit_hook`) *before* the candidate's code is imported;
4. runs the job's entry (``"module:function"``, called with the folder, the stages and a
   ``report(stage)`` callback that marks each stage's start) and sends its JSON result back
   over a pipe.

The server kills the worker's process group when one stage runs longer than
``Limits.stage_wall_s`` of wall time. A hang, a crash (a signal such as SIGSEGV), the CPU
limit, a worker that exits without a result: each comes back as a `Failure` naming the
stage it happened in, never as an exception of the caller's.

What the audit hook refuses (raising PermissionError in the candidate, and recording the
first refusal so that code which catches the error is still rejected; `refusals`):

- network: creating any socket (``socket.__new__``, every address family), ``connect``,
  ``bind``, ``sendto``/``sendmsg``, name lookups (``getaddrinfo``, ``gethostbyname``, ...)
  and urllib/http.client/ftplib/smtplib connections; importing ``socket``, ``ssl``,
  ``http.client``, ``urllib.request``, ``requests``, ``httpx``, ``urllib3`` or ``aiohttp``
  (they are dropped from ``sys.modules`` in the worker so that an ``import`` is seen);
- files: ``open`` (builtin, ``io``, ``os.open``) for writing anywhere, and for reading
  outside the candidate's folder, the Python install's library folders (stdlib, the venv's
  site-packages) and the project's own packages; listing a directory outside those;
  removing, renaming, linking, ``chmod``/``chown``/``utime``/``truncate`` of any path;
  ``sqlite3.connect``;
- processes: ``os.system``, ``os.exec*``, ``os.posix_spawn``, ``os.spawn*``, ``os.fork``,
  ``os.forkpty``, ``subprocess.Popen``, ``os.kill``/``killpg``, ``signal.pthread_kill``,
  ``webbrowser.open``;
- native code: ``ctypes.dlopen``, ``ctypes.dlsym`` and ``ctypes.call_function`` (no calling
  into libc past the hook).

The server (so each worker) gets only `PASSED_ENV` of the caller's environment variables
(``PATH``, ``HOME``, the locale, ...): an API key in the environment is not the candidate's
to read.

What it does not do: an audit hook sees only what Python itself audits. Native code (a C
extension, numpy, OpenCV) can open and read files and make system calls unseen; the hook can
be defeated by code written to defeat it (it lives in the same interpreter as the candidate).
Writes that native code makes are still stopped by ``RLIMIT_FSIZE`` 0 (an empty file can
still be created). The worker runs as the calling user, with that user's permissions, in the
same network namespace. It keeps buggy and careless code from doing damage and turns what it
tries into a rejection; it is not a boundary against an adversary. Code from a source you do
not trust runs inside a container or a VM, as an unprivileged user.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import resource
import select
import signal
import site
import subprocess
import sys
import sysconfig
import time
import traceback
from collections.abc import Callable, Iterable, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

#: limits on `Limits` fields, so a typo cannot switch a limit off
MAX_STAGE_WALL_S = 3600.0
MAX_CPU_S = 36_000.0
MIN_MEMORY_MB, MAX_MEMORY_MB = 64, 1 << 20
#: how long a new server may take to import its warm modules
SERVER_START_S = 120.0
#: a worker's result larger than this is refused (a candidate flooding the pipe)
MAX_RESULT_BYTES = 4 << 20
#: modules imported once by the server, so each worker starts with them loaded
WARM_MODULES = ("numpy", "gymnasium")
#: the worker drops these from ``sys.modules`` and refuses importing them again
NETWORK_MODULES = frozenset({"socket", "_socket", "ssl", "_ssl", "http.client",
                             "urllib.request", "ftplib", "smtplib", "poplib", "imaplib",
                             "requests", "httpx", "urllib3", "aiohttp"})
_NETWORK_EVENTS = frozenset({
    "socket.__new__", "socket.bind", "socket.connect", "socket.sendto", "socket.sendmsg",
    "socket.getaddrinfo", "socket.gethostbyname", "socket.gethostbyaddr",
    "socket.getnameinfo", "socket.sethostname", "urllib.Request", "http.client.connect",
    "ftplib.connect", "smtplib.connect", "poplib.connect", "imaplib.open", "nntplib.connect",
    "telnetlib.Telnet.open"})
_PROCESS_EVENTS = frozenset({
    "os.system", "os.exec", "os.posix_spawn", "os.spawn", "os.fork", "os.forkpty",
    "os.startfile", "subprocess.Popen", "os.kill", "os.killpg", "signal.pthread_kill",
    "webbrowser.open", "pty.spawn"})
_NATIVE_EVENTS = frozenset({"ctypes.dlopen", "ctypes.dlsym", "ctypes.dlsym/handle",
                            "ctypes.call_function"})
_CHANGE_EVENTS = frozenset({
    "os.remove", "os.rename", "os.rmdir", "os.mkdir", "os.chmod", "os.chown", "os.chflags",
    "os.lchflags", "os.link", "os.symlink", "os.truncate", "os.utime", "os.setxattr",
    "os.removexattr", "shutil.rmtree", "shutil.copyfile", "shutil.copymode",
    "shutil.copystat", "shutil.move", "shutil.chown", "sqlite3.connect",
    "sqlite3.connect/handle"})
_LIST_EVENTS = frozenset({"os.listdir", "os.scandir"})
_WRITE_FLAGS = os.O_WRONLY | os.O_RDWR | os.O_CREAT | os.O_APPEND | os.O_TRUNC
_DEVICES = ("/dev/null", "/dev/urandom", "/dev/random")
#: the environment variables the server (and so each worker) gets from this process, with
#: ``LC_*``; every other one (an API key, a token) stays out of the candidate's reach
PASSED_ENV = frozenset({"PATH", "HOME", "LANG", "TZ", "TMPDIR", "VIRTUAL_ENV", "PYTHONPATH",
                        "PYTHONHASHSEED"})


@dataclass(frozen=True)
class Limits:
    """What one job (one candidate, all its stages) may use."""

    stage_wall_s: float = 30.0  #: wall time of any one stage
    cpu_s: float = 120.0  #: CPU time of the whole job
    memory_mb: int = 1024  #: address space the worker may add to the server's

    def __post_init__(self) -> None:
        for name, low, high in (("stage_wall_s", 0.0, MAX_STAGE_WALL_S),
                                ("cpu_s", 0.0, MAX_CPU_S)):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v) \
                    or not low < v <= high:
                raise ValueError(f"limits {name} = {v!r}: must be a number of seconds in "
                                 f"({low:g}, {high:g}]")
        m = self.memory_mb
        if isinstance(m, bool) or not isinstance(m, int) or not \
                MIN_MEMORY_MB <= m <= MAX_MEMORY_MB:
            raise ValueError(f"limits memory_mb = {m!r}: must be an integer "
                             f"{MIN_MEMORY_MB}..{MAX_MEMORY_MB}")


@dataclass(frozen=True)
class Failure:
    """Why a job produced no result: ``kind`` is ``timeout``, ``cpu``, ``signal``, ``exit``
    or ``protocol``; ``stage`` is the stage it was in (the last one reported)."""

    kind: str
    stage: str
    detail: str


@dataclass(frozen=True)
class Outcome:
    """A job's result (the entry's JSON-able return value) or its `Failure`, and the CPU and
    wall seconds its worker used."""

    result: Any
    failure: Failure | None
    cpu_s: float
    wall_s: float


# ------------------------------------------------------------------------- the audit hook

_refusals: list[str] = []


def refusals() -> list[str]:
    """What the audit hook has refused in this process, first first (empty without a hook)."""
    return list(_refusals)


def read_roots() -> tuple[str, ...]:
    """Folders any job may read besides its own: the Python install's library folders (the
    stdlib, the venv's site-packages) and the folders of the project's packages."""
    paths = set()
    for scheme_vars in (None, {"base": sys.base_prefix, "platbase": sys.base_exec_prefix}):
        found = sysconfig.get_paths(vars=scheme_vars) if scheme_vars else sysconfig.get_paths()
        paths.update(found[k] for k in ("stdlib", "platstdlib", "purelib", "platlib"))
    paths.update(site.getsitepackages())
    for name in ("trainer", "device", "bridge", "shaders"):
        module = sys.modules.get(name)
        if module is not None and getattr(module, "__file__", None):
            paths.add(os.path.dirname(module.__file__))
    return tuple(sorted(os.path.realpath(p) for p in paths if p))


def install_audit_hook(folder: str | os.PathLike[str], roots: Iterable[str]) -> None:
    """Refuse, for the rest of this process's life, what the module docstring lists: reads
    outside ``folder`` and ``roots``, every write, network, process and ctypes access."""
    base = os.path.realpath(folder)
    allowed = tuple(r.rstrip(os.sep) + os.sep for r in (base, *roots))
    devices = frozenset(_DEVICES)
    record = _refusals.append
    fsdecode, realpath, join = os.fsdecode, os.path.realpath, os.path.join

    def resolved(path: Any) -> str:
        return realpath(join(os.getcwd(), fsdecode(path)))

    def readable(path: Any) -> bool:
        p = resolved(path)
        return p in devices or (p + os.sep).startswith(allowed)

    def refuse(what: str) -> None:
        record(what)
        raise PermissionError(f"sandbox refused {what}")

    def hook(event: str, args: tuple[Any, ...]) -> None:
        if event == "open":
            path, mode, flags = args
            if path is None or isinstance(path, int):
                return  # an already open descriptor
            writing = bool((flags or 0) & _WRITE_FLAGS) or (
                isinstance(mode, str) and any(c in mode for c in "wax+"))
            if writing and resolved(path) != "/dev/null":
                refuse(f"open {fsdecode(path)!r} for writing (no file may be written)")
            if not writing and not readable(path):
                refuse(f"open {fsdecode(path)!r} for reading (outside the candidate's folder)")
        elif event in _NETWORK_EVENTS:
            refuse(f"network access ({event})")
        elif event == "import":
            name = args[0]
            if name in NETWORK_MODULES or name.partition(".")[0] in NETWORK_MODULES:
                refuse(f"import of {name} (network)")
        elif event in _PROCESS_EVENTS:
            refuse(f"starting or signalling a process ({event})")
        elif event in _NATIVE_EVENTS:
            refuse(f"native code through ctypes ({event})")
        elif event in _CHANGE_EVENTS:
            refuse(f"changing the filesystem ({event} {fsdecode(args[0])!r})"
                   if args and isinstance(args[0], str | bytes | os.PathLike)
                   else f"changing the filesystem ({event})")
        elif event in _LIST_EVENTS:
            path = args[0] if args and args[0] is not None else "."
            if not isinstance(path, int) and not readable(path):
                refuse(f"listing {fsdecode(path)!r} (outside the candidate's folder)")

    sys.addaudithook(hook)


# ---------------------------------------------------------------------------- the worker


def _worker(job: dict[str, Any], out_fd: int, baseline_as: int) -> None:
    """The forked worker: limits, hook, entry, result. Never returns."""
    status = 0
    try:
        os.setpgid(0, 0)
        null = os.open(os.devnull, os.O_RDWR)
        for fd in (0, 1, 2):
            os.dup2(null, fd)
        os.close(null)
        folder = job["folder"]
        limits = Limits(**job["limits"])
        cpu = max(1, math.ceil(limits.cpu_s))
        resource.setrlimit(resource.RLIMIT_CPU, (cpu, cpu + 1))
        resource.setrlimit(resource.RLIMIT_AS, (baseline_as + (limits.memory_mb << 20),) * 2)
        resource.setrlimit(resource.RLIMIT_FSIZE, (0, 0))
        resource.setrlimit(resource.RLIMIT_CORE, (0, 0))
        signal.signal(signal.SIGPIPE, signal.SIG_DFL)
        os.chdir(folder)
        sys.path.insert(0, folder)
        sys.dont_write_bytecode = True
        for name in [m for m in sys.modules if m.partition(".")[0] in NETWORK_MODULES
                     or m in NETWORK_MODULES]:
            del sys.modules[name]
        entry = _resolve(job["entry"])
        install_audit_hook(folder, job["roots"])

        def report(stage: str) -> None:
            _send(out_fd, {"stage": stage})

        result = entry(Path(folder), tuple(job["stages"]), report)
        _send(out_fd, {"result": result})
    except BaseException:  # noqa: B036 - anything the entry lets out is this job's failure
        status = 3
        try:
            _send(out_fd, {"error": traceback.format_exc(limit=8)[-4000:]})
        except BaseException:  # noqa: B036
            status = 4
    finally:
        os._exit(status)


def _send(fd: int, doc: dict[str, Any]) -> None:
    data = (json.dumps(doc, allow_nan=False) + "\n").encode()
    while data:
        data = data[os.write(fd, data):]


def _resolve(spec: str) -> Callable[..., Any]:
    from device.entry_points import resolve

    return resolve(spec)


def _address_space() -> int:
    """This process's mapped address space in bytes (``VmSize``)."""
    with open("/proc/self/status", "rb") as f:
        for line in f:
            if line.startswith(b"VmSize:"):
                return int(line.split()[1]) * 1024
    return 0


# ---------------------------------------------------------------------------- the server


def _run_job(job: dict[str, Any]) -> dict[str, Any]:
    """Fork one worker for ``job``, watch it, and say what came of it (a JSON-able dict)."""
    limits = Limits(**job["limits"])
    baseline = _address_space()
    r, w = os.pipe()
    start = time.monotonic()
    pid = os.fork()
    if pid == 0:
        os.close(r)
        _worker(job, w, baseline)
    os.close(w)
    stage, buf, result, error, failure = "", b"", None, None, None
    deadline = start + limits.stage_wall_s
    killed = False
    try:
        while True:
            left = deadline - time.monotonic()
            if left <= 0:
                failure = {"kind": "timeout", "detail": f"the stage ran past its wall-time "
                                                        f"limit of {limits.stage_wall_s:g} s "
                                                        "(a hang, or far too slow)"}
                break
            if not select.select([r], [], [], left)[0]:
                continue
            chunk = os.read(r, 1 << 16)
            if not chunk:
                break
            buf += chunk
            if len(buf) > MAX_RESULT_BYTES:
                failure = {"kind": "protocol",
                           "detail": f"wrote more than {MAX_RESULT_BYTES >> 20} MiB of result"}
                break
            *lines, buf = buf.split(b"\n")
            for line in lines:
                msg = json.loads(line)
                if "stage" in msg:
                    stage = str(msg["stage"])
                    deadline = time.monotonic() + limits.stage_wall_s
                elif "result" in msg:
                    result = msg["result"]
                elif "error" in msg:
                    error = str(msg["error"])
    except (ValueError, UnicodeDecodeError) as exc:
        failure = {"kind": "protocol", "detail": f"sent something other than JSON lines ({exc})"}
    finally:
        os.close(r)
        try:
            os.killpg(pid, signal.SIGKILL)  # the worker and anything it started
        except (ProcessLookupError, PermissionError):  # its group is not there yet
            with contextlib.suppress(ProcessLookupError):
                os.kill(pid, signal.SIGKILL)
        killed = failure is not None
        _, status, usage = os.wait4(pid, 0)
    wall = time.monotonic() - start
    cpu = usage.ru_utime + usage.ru_stime
    if failure is None and result is None:
        failure = _exit_failure(status, error, limits)
    elif killed and failure is not None and failure["kind"] == "timeout" and \
            os.WIFSIGNALED(status) and os.WTERMSIG(status) == signal.SIGXCPU:
        failure = _exit_failure(status, error, limits)
    if failure is not None:
        failure["stage"] = stage
        result = None
    return {"result": result, "failure": failure, "cpu_s": cpu, "wall_s": wall}


def _exit_failure(status: int, error: str | None, limits: Limits) -> dict[str, str]:
    if os.WIFSIGNALED(status):
        sig = os.WTERMSIG(status)
        if sig == signal.SIGXCPU or (sig == signal.SIGKILL and error is None):
            return {"kind": "cpu" if sig == signal.SIGXCPU else "signal",
                    "detail": f"ran past its CPU limit of {limits.cpu_s:g} s"
                    if sig == signal.SIGXCPU else "killed by SIGKILL"}
        return {"kind": "signal", "detail": f"crashed: killed by {signal.Signals(sig).name}"}
    code = os.WEXITSTATUS(status) if os.WIFEXITED(status) else status
    if error:
        return {"kind": "exit", "detail": error.strip().splitlines()[-1]}
    return {"kind": "exit", "detail": f"exited with status {code} without a result"}


def serve(warm: Sequence[str] = WARM_MODULES) -> None:
    """The fork server's main loop: jobs as JSON lines on stdin, outcomes on the original
    stdout (this process's own ``print``s go to stderr)."""
    out = os.fdopen(os.dup(1), "w")
    os.dup2(2, 1)
    loaded = []
    for name in warm:
        try:
            __import__(name)
            loaded.append(name)
        except Exception as exc:  # a warm module is an optimisation: its job says what fails
            print(f"sandbox: warm module {name} not loaded: {exc}", file=sys.stderr)
    roots = read_roots()
    out.write(json.dumps({"ready": True, "warm": loaded}) + "\n")
    out.flush()
    for line in sys.stdin:
        job = json.loads(line)
        job["roots"] = roots
        out.write(json.dumps(_run_job(job)) + "\n")
        out.flush()


# ---------------------------------------------------------------------------- the client


class Sandbox:
    """A warmed fork server and the jobs it runs, one at a time (`run`). Start it with
    ``with Sandbox(warm=...) as box:``; `close` ends it. Not shared between threads."""

    def __init__(self, warm: Sequence[str] = WARM_MODULES) -> None:
        self.warm = tuple(warm)
        self._proc: subprocess.Popen[bytes] | None = None
        self.started = 0  #: servers started (a dead server is restarted on the next job)

    def __enter__(self) -> Sandbox:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def start(self) -> None:
        """Start the server (if not running) and wait until its warm modules are loaded."""
        if self._proc is not None and self._proc.poll() is None:
            return
        # only these of this process's variables: the candidate must not read an API key
        env = {k: v for k, v in os.environ.items() if k in PASSED_ENV or k.startswith("LC_")}
        env.update(OPENBLAS_NUM_THREADS="1", OMP_NUM_THREADS="1", MKL_NUM_THREADS="1",
                   PYTHONDONTWRITEBYTECODE="1")
        code = f"from trainer.lab.craft.sandbox import serve; serve({list(self.warm)!r})"
        root = str(Path(__file__).resolve().parents[3])
        env["PYTHONPATH"] = os.pathsep.join(p for p in (root, env.get("PYTHONPATH")) if p)
        self._proc = subprocess.Popen([sys.executable, "-c", code], stdin=subprocess.PIPE,
                                      stdout=subprocess.PIPE, env=env, cwd=root)
        self.started += 1
        ready = self._read(SERVER_START_S)
        if not ready or not ready.get("ready"):
            self.close()
            raise RuntimeError("sandbox server did not start (its errors are above)")

    def run(self, folder: Path, entry: str, stages: Sequence[str],
            limits: Limits | None = None) -> Outcome:
        """Run ``entry(folder, stages, report)`` in a fresh worker under ``limits``."""
        limits = limits or Limits()
        job = {"folder": str(Path(folder).resolve()), "entry": entry, "stages": list(stages),
               "limits": asdict(limits)}
        # the server bounds each stage; this bounds a server that stops answering
        budget = limits.stage_wall_s * (len(stages) + 2) + 30.0
        for attempt in (1, 2):
            self.start()
            assert self._proc is not None and self._proc.stdin is not None
            try:
                self._proc.stdin.write((json.dumps(job) + "\n").encode())
                self._proc.stdin.flush()
                reply = self._read(budget)
            except (BrokenPipeError, OSError):
                reply = None
            if reply is not None:
                failure = reply.get("failure")
                return Outcome(reply.get("result"), Failure(**failure) if failure else None,
                               float(reply["cpu_s"]), float(reply["wall_s"]))
            self.close()
            if attempt == 2:
                raise RuntimeError(f"sandbox server died twice running {folder}")
        raise AssertionError("unreachable")

    def _read(self, timeout: float) -> dict[str, Any] | None:
        proc = self._proc
        assert proc is not None and proc.stdout is not None
        if not select.select([proc.stdout], [], [], timeout)[0]:
            return None
        line = proc.stdout.readline()
        return json.loads(line) if line else None

    def close(self) -> None:
        """End the server (its workers are gone with their jobs)."""
        proc, self._proc = self._proc, None
        if proc is None:
            return
        try:
            if proc.stdin is not None:
                proc.stdin.close()
            proc.wait(timeout=5)
        except (OSError, subprocess.TimeoutExpired):
            proc.kill()
            proc.wait()
        if proc.stdout is not None:
            proc.stdout.close()

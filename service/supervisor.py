"""`python -m service` as a supervisor: a parent that has imported everything (torch, FastAPI,
gRPC: 3-5 s of a restart on this VM) forks the process that serves, and forks another at once
when that one dies (kill -9, the OOM killer, a crash in native code), so that a crash costs a
fork and a warm-up instead of a cold start (the zygote of gunicorn's --preload).

- The HTTP socket is bound once, here, and inherited by every serving process: connections
  that arrive between two of them wait in its backlog instead of being refused. gRPC binds its
  port in each serving process (grpc.aio has no way to adopt a socket; a port 0 is chosen here
  once and kept for all of them).
- Before the first fork the parent builds FastAPI's routes once (their pydantic models); once
  the first serving process is ready, the parent loads the bundles too (`load_entries`),
  and the next serving processes start from that copy (copy-on-write) unless a bundle's
  manifest has changed since (a knowledge-base add rewrites it): then they load from disk,
  and the parent loads them again once that one is ready.
- Fork safety: the parent computes nothing and starts no thread of its own: its torch and FAISS
  threads are set to 1 before it loads (no OpenMP pool exists to be inherited; it checks that
  loading started no thread, else it keeps no copy), gRPC's core is never started here
  (GRPC_ENABLE_FORK_SUPPORT is not needed), no event loop runs here.
- SIGTERM / SIGINT: the parent stops listening, the serving process gets SIGTERM, drains, and
  the parent exits with its status (0). A serving process that exits by itself with 0, 1 or 2
  (stopped, a bundle that failed to load, bad settings) ends the parent with that status;
  killed by a signal or any other status, it is replaced at once, or after a back-off when it
  died before it was ever ready (5 such deaths in a row: exit 1).
- A serving process dies with the parent (PR_SET_PDEATHSIG): a kill -9 of the parent leaves
  no orphan holding the ports, and the orchestrator's restart is a cold start.
"""

from __future__ import annotations

import contextlib
import ctypes
import gc
import hashlib
import logging
import os
import signal
import socket
import sys
import time
import traceback
from collections.abc import Callable, Coroutine
from dataclasses import dataclass, field
from pathlib import Path

from ragdp.digest import MANIFEST
from ragdp.threads import set_threads

from .config import BundleRef, Settings
from .registry import Entry, Loader, load_entries
from .server import bind

log = logging.getLogger("service.supervisor")

SIGNALS = {signal.SIGCHLD, signal.SIGTERM, signal.SIGINT, signal.SIGUSR1}
STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM)
READY_SIGNAL = signal.SIGUSR1        # a serving process to its parent: ready
MAX_EARLY_DEATHS = 5                 # serving processes in a row that died before ready
BACKOFF_S = 0.5                      # before the next after such a death, doubling each time
PR_SET_PDEATHSIG = 1

# serve(settings, http_socket, loader, on_ready) -> exit status (service.__main__.serve)
Serve = Callable[..., Coroutine[object, object, int]]


def supported() -> bool:
    return sys.platform.startswith("linux") and hasattr(os, "fork")


def bundles_fingerprint(refs: list[BundleRef]) -> str:
    """sha256 over the bundles' manifests, which hold every file's sha256."""
    h = hashlib.sha256()
    for ref in refs:
        h.update(str(ref.path.resolve()).encode())
        with contextlib.suppress(OSError):
            h.update(hashlib.sha256((Path(ref.path) / MANIFEST).read_bytes()).digest())
    return h.hexdigest()


def _threads() -> int:
    try:
        return len(os.listdir("/proc/self/task"))
    except OSError:
        return -1


@dataclass
class Preload:
    """The bundles loaded in the parent, for the serving processes forked after the first."""
    refs: list[BundleRef]
    device: str
    fingerprint: str | None = None      # of the bundles when last loaded (or tried) here
    entries: list[Entry] | None = None
    unsafe: bool = False                # loading started a thread here: never again

    def wanted(self) -> bool:
        """Not loaded yet, or a bundle has changed on disk since (a knowledge-base add)."""
        return not self.unsafe and self.fingerprint != bundles_fingerprint(self.refs)

    def load(self) -> None:
        before, fp, t = _threads(), bundles_fingerprint(self.refs), time.perf_counter()
        self.fingerprint, self.entries = fp, None
        try:
            entries = load_entries(self.refs, self.device)
        except Exception as e:  # noqa: BLE001 - the serving processes load from disk instead
            log.warning("the supervisor could not load the bundles (%s): serving processes "
                        "will load them from disk", e)
            return
        if _threads() > before:
            self.unsafe = True
            log.warning("loading the bundles started threads in the supervisor: not kept "
                        "(a fork would inherit them)")
            return
        if bundles_fingerprint(self.refs) != fp:
            self.fingerprint = None      # changed while loading: again at the next ready
            return
        self.entries = entries
        log.info("supervisor: bundles loaded in %.2f s for the next serving processes",
                 time.perf_counter() - t)

    def loader(self) -> Loader:
        """The entries loaded here if every bundle is unchanged since, else a load from disk
        (runs in the serving process)."""
        def load() -> list[Entry]:
            if self.entries is not None and bundles_fingerprint(self.refs) == self.fingerprint:
                log.info("policies loaded before the fork: %s",
                         ", ".join(e.name for e in self.entries))
                return self.entries
            return load_entries(self.refs, self.device)
        return load


def prime(settings: Settings) -> None:
    """Build once, here, what every serving process would build the first time it starts:
    FastAPI's routes and their pydantic models and validators (0.35 s of a serving process's
    start on this VM, 0.05 s once built here). Pure Python: no thread, socket or event loop."""
    from .http import create_app
    from .service import PolicyService
    create_app(PolicyService(settings, loader=list))


@dataclass
class Child:
    pid: int
    started: float = field(default_factory=time.monotonic)
    ready: bool = False


def _reserve(host: str) -> socket.socket:
    """A bound, not listening socket on a free port: the port every serving process's gRPC
    binds (SO_REUSEADDR lets it; nothing else gets the port meanwhile)."""
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    sock = socket.socket(family, socket.SOCK_STREAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    sock.bind((host, 0))
    return sock


def _serving_process(serve: Serve, settings: Settings, http: socket.socket,
                     loader: Loader, parent: int) -> None:
    """The forked child: serve until stopped; never returns."""
    code = 1
    try:
        with contextlib.suppress(Exception):
            ctypes.CDLL(None, use_errno=True).prctl(PR_SET_PDEATHSIG, signal.SIGKILL, 0, 0, 0)
        if os.getppid() != parent:              # the parent died before prctl
            os._exit(1)
        # SIGINT / SIGTERM stay blocked until serve() has its handlers (then it unblocks them)
        signal.pthread_sigmask(signal.SIG_UNBLOCK, SIGNALS - set(STOP_SIGNALS))
        import uvloop

        def ready() -> None:
            with contextlib.suppress(ProcessLookupError):
                os.kill(parent, READY_SIGNAL)
        code = uvloop.run(serve(settings, http_socket=http, loader=loader, on_ready=ready))
    except SystemExit as e:
        code = e.code if isinstance(e.code, int) else 1
    except KeyboardInterrupt:
        code = 130
    except BaseException:  # noqa: BLE001 - reported, then the parent decides
        traceback.print_exc()
    finally:
        logging.shutdown()
        with contextlib.suppress(Exception):
            sys.stdout.flush()
            sys.stderr.flush()
        os._exit(code)


def _describe(status: int) -> str:
    if os.WIFSIGNALED(status):
        return f"was killed by {signal.Signals(os.WTERMSIG(status)).name}"
    return f"exited with status {os.waitstatus_to_exitcode(status)}"


def supervise(settings: Settings, serve: Serve) -> int:
    """Serve `settings` in forked processes until SIGTERM / SIGINT; the exit status."""
    http = bind(settings.host, settings.http_port)
    grpc_hold = _reserve(settings.host) if settings.grpc_port == 0 else None
    child_settings = settings.model_copy(update={
        "http_port": http.getsockname()[1],
        "grpc_port": grpc_hold.getsockname()[1] if grpc_hold else settings.grpc_port})
    set_threads(1)              # whatever the parent runs stays on its one thread (no pool)
    prime(child_settings)
    preload = Preload(settings.bundle_refs, settings.device)
    mask = signal.pthread_sigmask(signal.SIG_BLOCK, SIGNALS)
    try:
        return _run(serve, child_settings, http, grpc_hold, preload)
    finally:
        http.close()
        if grpc_hold is not None:
            grpc_hold.close()
        signal.pthread_sigmask(signal.SIG_SETMASK, mask)


def _run(serve: Serve, child_settings: Settings, http: socket.socket,
         grpc_hold: socket.socket | None, preload: Preload) -> int:
    def spawn() -> Child:
        parent = os.getpid()
        # the parent's objects out of the collector's sight: the child's collections do not
        # write to their pages (copy-on-write faults; measured here: ~0.1 s of its start)
        gc.freeze()
        pid = os.fork()
        if pid == 0:
            if grpc_hold is not None:
                grpc_hold.close()
            _serving_process(serve, child_settings, http, preload.loader(), parent)
        log.info("supervisor %d: serving process %d", parent, pid)
        return Child(pid)

    child: Child | None = spawn()
    stopping = False
    early_deaths = 0
    respawn_at: float | None = None
    while True:
        timeout = None if respawn_at is None else max(0.0, respawn_at - time.monotonic())
        info = signal.sigtimedwait(SIGNALS, timeout) if timeout is not None else \
            signal.sigwaitinfo(SIGNALS)
        if info is None:                                   # the back-off is over
            respawn_at = None
            child = spawn()
            continue
        if info.si_signo in STOP_SIGNALS:
            if not stopping:
                stopping = True
                log.info("supervisor: stopping")
                http.close()            # the serving process's copy closes as it drains
                if grpc_hold is not None:
                    grpc_hold.close()
            if child is None:
                return 0
            with contextlib.suppress(ProcessLookupError):
                os.kill(child.pid, signal.SIGTERM)
        elif info.si_signo == READY_SIGNAL:
            if child is not None and info.si_pid == child.pid and not child.ready:
                child.ready, early_deaths = True, 0
                if not stopping and preload.wanted():
                    preload.load()
        elif info.si_signo == signal.SIGCHLD:
            while True:          # reap every child (in a container this is PID 1: orphans too)
                try:
                    pid, status = os.waitpid(-1, os.WNOHANG)
                except ChildProcessError:
                    break
                if pid == 0:
                    break
                if child is None or pid != child.pid:
                    continue
                dead, child = child, None
                code = os.waitstatus_to_exitcode(status)
                if stopping:
                    return code if code >= 0 else 1
                if code in (0, 1, 2):
                    log.info("supervisor: the serving process %s: exiting with it",
                             _describe(status))
                    return code
                lived = time.monotonic() - dead.started
                if dead.ready:
                    log.warning("supervisor: serving process %d %s after %.1f s: starting "
                                "another", dead.pid, _describe(status), lived)
                    child = spawn()
                    continue
                early_deaths += 1
                if early_deaths >= MAX_EARLY_DEATHS:
                    log.error("supervisor: %d serving processes in a row died before they "
                              "were ready (the last %s): giving up", early_deaths,
                              _describe(status))
                    return 1
                delay = BACKOFF_S * 2 ** (early_deaths - 1)
                log.warning("supervisor: serving process %d %s before it was ready: another "
                            "in %.1f s", dead.pid, _describe(status), delay)
                respawn_at = time.monotonic() + delay

"""python -m service.ray: the policy server as a Ray Serve deployment (docs/scaling.md).

    python -m service.ray [--bundle [NAME=]DIR ...] [--http-port 8000 --grpc-port 50051 ...]
        [--replicas N | --autoscale MIN:MAX] [--replica-cpus C] [--address local|auto|HOST:PORT]

The plain server's flags and RAGDP_* variables mean what they mean for `python -m service`;
each replica has its own runtime and batching. `--address local` (the default) starts a
one-machine Ray cluster in this process; `auto` joins the cluster started here with `ray start
--head`; HOST:PORT joins that one. HTTP is Ray Serve's proxy on --http-port (every node with a
replica), gRPC the front on --grpc-port (the head node). The process stays in the foreground:
SIGTERM or SIGINT removes the deployment (each replica answers what it holds) and exits 0.

Exit status: 0 stopped by SIGTERM or SIGINT (during start-up too: what was started is
removed); 1 the deployment failed to start (Serve's message says why); 2 bad settings, a
missing bundle, Ray not installed, or no cluster at --address.
"""

from __future__ import annotations

import argparse
import logging
import signal
import sys
import threading

from ragdp.errors import ConfigError, cli

from ..config import load_settings, parser
from ..registry import check_bundles

log = logging.getLogger("service.ray")


def _ray_args(ap: argparse.ArgumentParser) -> None:
    g = ap.add_argument_group("Ray")
    n = g.add_mutually_exclusive_group()
    n.add_argument("--replicas", type=int, default=None,
                   help="policy replicas, each with its own runtime and batching (default 1)")
    n.add_argument("--autoscale", metavar="MIN:MAX", default=None,
                   help="let Serve scale the replicas between MIN and MAX by load")
    g.add_argument("--replica-cpus", type=float, default=1.0,
                   help="Ray CPUs reserved per replica (default 1)")
    g.add_argument("--address", default="local",
                   help="local (start a cluster here, the default), auto (the cluster of "
                        "`ray start --head` on this machine) or HOST:PORT")
    g.add_argument("--num-cpus", type=int, default=None,
                   help="CPUs of a --address local cluster (default: all)")


def parse(argv: list[str] | None):
    """(Settings, Scaling, Ray options). The plain server's parser with a Ray group: its help
    and errors cover every flag; the server's flags then go through load_settings."""
    from .deployment import Scaling
    full = parser()
    full.prog, full.description = "python -m service.ray", __doc__.split("\n\n")[0]
    _ray_args(full)
    full.parse_args(argv)
    ray_only = argparse.ArgumentParser(add_help=False)
    _ray_args(ray_only)
    opts, rest = ray_only.parse_known_args(argv)
    settings = load_settings(rest)
    autoscale = None
    if opts.autoscale is not None:
        lo, sep, hi = opts.autoscale.partition(":")
        if not (sep and lo.isdigit() and hi.isdigit() and 1 <= int(lo) <= int(hi)):
            raise ConfigError(f"--autoscale must be MIN:MAX with 1 <= MIN <= MAX, got "
                              f"{opts.autoscale!r}")
        autoscale = (int(lo), int(hi))
    replicas = 1 if opts.replicas is None else opts.replicas
    if replicas < 1:
        raise ConfigError("--replicas must be at least 1")
    if opts.replica_cpus < 0:
        raise ConfigError("--replica-cpus must be >= 0")
    return settings, Scaling(replicas, autoscale, opts.replica_cpus), opts


def _bounded(fn, timeout_s: float) -> None:
    t = threading.Thread(target=fn, name="ragdp-teardown", daemon=True)
    t.start()
    t.join(timeout_s)
    if t.is_alive():
        log.warning("teardown did not finish within %.0f s (is the Ray cluster gone?)",
                    timeout_s)


@cli("python -m service.ray", needs=("serve", "ray"))
def main(argv: list[str] | None = None) -> int:
    settings, scaling, opts = parse(argv)
    logging.basicConfig(level=settings.log_level.upper(),
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    check_bundles(settings.bundle_refs)
    try:
        import ray  # noqa: F401
        from ray import serve  # noqa: F401
    except ImportError:
        raise ConfigError("Ray Serve is not installed: pip install './[ray]' (python -m "
                          "service needs no Ray)") from None
    from .cluster import absolute, connect, deploy, undeploy, with_ports
    # SIGTERM and SIGINT only set `stop`: the deployment starts in a thread, never interrupted
    # inside Ray's calls. ray.init (here) installs its own SIGTERM handler (exit 15): ours go
    # back in once it returns; a SIGTERM during ray.init itself ends it with SystemExit.
    stop = threading.Event()

    def handle_signals() -> None:
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, lambda *_: stop.set())
    handle_signals()
    local = opts.address == "local"
    settings = with_ports(absolute(settings))
    phase: dict = {"connected": False, "error": None}
    try:
        connect(opts.address, opts.num_cpus)
        phase["connected"] = True
    except SystemExit:
        stop.set()
    handle_signals()

    def start() -> None:
        try:
            deploy(settings, scaling)
        except BaseException as e:  # noqa: BLE001 - handed to the main thread
            phase["error"] = e

    starter = threading.Thread(target=start, name="ragdp-start", daemon=True)
    if not stop.is_set():
        starter.start()
    while starter.is_alive() and not stop.is_set():
        starter.join(0.2)
    try:
        err = phase["error"]
        if isinstance(err, RuntimeError) and not stop.is_set():
            log.error("the deployment failed to start: %s", err)
            return 1
        if err is not None and not stop.is_set():
            raise err
        if not stop.is_set():
            n = f"{scaling.autoscale[0]}-{scaling.autoscale[1]}" if scaling.autoscale \
                else str(scaling.replicas)
            log.info("ready: %s replica(s); HTTP on %s:%d (Serve's proxy), gRPC on %s:%d",
                     n, settings.host, settings.http_port, settings.host, settings.grpc_port)
            while not stop.wait(1.0):
                pass
        log.info("stopping")
        return 0
    finally:
        # whatever was deployed (a failed or half-done start too) is removed; bounded: when
        # the cluster died under us (a SIGTERM sent to the whole process group reaches a local
        # cluster's raylet too), Serve's calls would wait for it forever
        grace = settings.shutdown_grace_s
        if phase["connected"]:
            _bounded(lambda: undeploy(stop_serve=local, timeout_s=grace + 20), grace + 40)
        if local:
            import ray
            _bounded(ray.shutdown, 30)


if __name__ == "__main__":
    sys.exit(main())

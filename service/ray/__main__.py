"""python -m service.ray: the policy server as a Ray Serve deployment (docs/scaling.md).

    python -m service.ray [--bundle [NAME=]DIR ...] [--http-port 8000 --grpc-port 50051 ...]
        [--replicas N | --autoscale MIN:MAX] [--replica-cpus C] [--address local|auto|HOST:PORT]

The plain server's flags and RAGDP_* variables mean what they mean for `python -m service`;
each replica has its own runtime and batching. `--address local` (the default) starts a
one-machine Ray cluster in this process; `auto` joins the cluster started here with `ray start
--head`; HOST:PORT joins that one. HTTP is Ray Serve's proxy on --http-port (every node with a
replica), gRPC the front on --grpc-port (the head node). The process stays in the foreground:
SIGTERM or SIGINT removes the deployment (each replica answers what it holds) and exits 0.

Exit status: 0 stopped; 1 the deployment failed to start (Serve's message says why); 2 bad
settings, a missing bundle, Ray not installed, or no cluster at --address; 130 interrupted
during start-up.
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


def _wait_for_signal() -> None:
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    while not stop.wait(1.0):
        pass


@cli("python -m service.ray")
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
    connect(opts.address, opts.num_cpus)
    settings = with_ports(absolute(settings))
    local = opts.address == "local"
    deployed = False
    try:
        try:
            deploy(settings, scaling)
        except RuntimeError as e:
            log.error("the deployment failed to start: %s", e)
            return 1
        deployed = True
        n = f"{scaling.autoscale[0]}-{scaling.autoscale[1]}" if scaling.autoscale \
            else str(scaling.replicas)
        log.info("ready: %s replica(s); HTTP on %s:%d (Serve's proxy), gRPC on %s:%d",
                 n, settings.host, settings.http_port, settings.host, settings.grpc_port)
        _wait_for_signal()
        log.info("stopping")
        return 0
    finally:
        if deployed or local:
            undeploy(stop_serve=local)
        if local:
            import ray
            ray.shutdown()


if __name__ == "__main__":
    sys.exit(main())

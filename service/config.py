"""Server settings: command-line flags over RAGDP_* environment variables over defaults."""

from __future__ import annotations

import argparse
import os
import typing
from collections.abc import Mapping
from pathlib import Path

from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from ragdp_wire.contract import MAX_IMAGE_BYTES, MAX_IMAGE_PIXELS

ROOT = Path(__file__).resolve().parents[1]
# The shipped bundles, all served when no bundle is named; the first one's default policy is
# the server's default (a request without `policy`).
DEFAULT_BUNDLES = (ROOT / "models" / "square_ph", ROOT / "models" / "pusht")
DEFAULT_BUNDLE = DEFAULT_BUNDLES[0]
ENV_PREFIX = "RAGDP_"
# Environment only, never a flag: a flag's value shows in `ps`.
SECRETS = frozenset({"api_key", "admin_key"})


class BundleRef(BaseModel):
    """A bundle to serve; its policies are registered as "<name>-<policy>" where name is the
    given NAME or, by default, the bundle's task."""
    model_config = ConfigDict(frozen=True)
    path: Path
    name: str | None = None

    @classmethod
    def parse(cls, text: str) -> BundleRef:
        name, sep, path = text.partition("=")
        if sep and name and "/" not in name:
            return cls(path=Path(path), name=name)
        return cls(path=Path(text))


def setting(default, doc: str, **bounds):
    """A setting: its default, its help (the flag's and docs/serving.md's) and its bounds. The
    flag (--NAME), the variable (RAGDP_NAME) and the default shown in `--help` derive from it."""
    if callable(default):
        return Field(default_factory=default, description=doc, **bounds)
    return Field(default, description=doc, **bounds)


class Settings(BaseModel):
    """Every server setting, defined once: `python -m service --help` lists each as a flag
    (`parser`), RAGDP_<NAME> sets it from the environment (`from_env`), docs/serving.md's table
    says the same (tests/test_service_cli.py checks). The keys (SECRETS) have no flag."""
    model_config = ConfigDict(frozen=True, extra="forbid")

    bundles: list[BundleRef] = setting(
        list, "a bundle to serve (repeatable; the variable: comma-separated); its policies "
              "are served as <NAME or task>-<policy>")
    host: str = setting("127.0.0.1", "bind address (0.0.0.0: every interface)")
    http_port: int = setting(8000, "HTTP port (0: any free one)", ge=0, le=65535)
    grpc_port: int = setting(50051, "gRPC port (0: any free one)", ge=0, le=65535)
    api_key: str | None = setting(None, "when set, required on both transports")
    admin_key: str | None = setting(
        None, "when set, admin calls (growing a knowledge base) are on, authenticated by this "
              "key (it must differ from RAGDP_API_KEY); unset, they answer 403")
    max_admin_body_bytes: int = setting(64 << 20, "an admin call's body limit", ge=1024)
    admin_nice: int = setting(10, "niceness of the process that builds a knowledge-base "
                                  "update", ge=0, le=19)
    max_batch: int = setting(16, "requests merged into one forward pass", ge=1, le=1024)
    max_wait_ms: float = setting(5.0, "the longest a batch waits for the company recent "
                                      "concurrency predicts", ge=0, le=1000)
    queue_size: int = setting(64, "waiting requests before 503 / RESOURCE_EXHAUSTED", ge=1)
    workers: int = setting(1, "inference threads", ge=1, le=64)
    torch_threads: int = setting(1, "intra-op threads of torch, FAISS and the engines (1 is "
                                    "fastest for these networks on a shared CPU)", ge=1, le=256)
    max_body_bytes: int = setting(1 << 20, "HTTP body (413 above) and gRPC message limit",
                                  ge=1024)
    max_nfe: int = setting(200, "network evaluations one request may cost (more: 422)", ge=1)
    max_image_pixels: int = setting(MAX_IMAGE_PIXELS, "image policies: pixels (H x W) of one "
                                                      "camera frame", ge=1)
    max_image_bytes: int = setting(MAX_IMAGE_BYTES, "image policies: bytes of one PNG / JPEG "
                                                    "frame (after base64 decoding)", ge=1)
    max_sessions: int = setting(4096, "warm-start sessions kept (least recently used dropped)",
                                ge=1)
    max_sessions_per_caller: int = setting(256, "of which one caller may hold (over it, it "
                                                "loses its own oldest)", ge=1)
    session_ttl_s: float = setting(60.0, "a session unused this long is forgotten", gt=0)
    # HTTP connection limits (service/connections.py): a client that sends nothing, or its
    # headers or body too slowly (total deadlines), is disconnected (slowloris); an idle
    # kept-alive connection is closed; at the connection limits the longest-waiting
    # connection gives way
    header_timeout_s: float = setting(10.0, "a request's complete headers must arrive within "
                                            "this (less up to 20 %) of the connection opening "
                                            "or its last response", gt=0)
    body_timeout_s: float = setting(10.0, "a request's whole body must arrive within this "
                                          "(less up to 20 %) of its headers, else 408", gt=0)
    admin_body_timeout_s: float = setting(120.0, "the same for admin calls", gt=0)
    keep_alive_s: float = setting(5.0, "an idle kept-alive connection is closed after this",
                                  gt=0)
    max_header_bytes: int = setting(16384, "request line and headers (more: 431)", ge=1024)
    max_connections: int = setting(8192, "open HTTP connections (at the limit a new one "
                                         "closes the one that has waited longest)", ge=1)
    max_connections_per_client: int = setting(128, "open HTTP connections per client address",
                                              ge=1)
    # a client whose requests keep being refused for its own fault (bad input, no key, too
    # large: service.front.RefusalPacer) gets its further refusals later, on both transports
    refusal_rate: float = setting(20.0, "refusals per second a client address gets at once, "
                                        "past the burst (more wait, up to 1 s each)", gt=0)
    refusal_burst: int = setting(100, "refusals a client address gets at once before the rate "
                                      "applies", ge=1)
    # TLS (both transports): certificate chain and key files (PEM); with a client CA file,
    # clients must present a certificate it signed (mutual TLS)
    tls_cert_file: Path | None = setting(None, "TLS: the PEM certificate chain (with the key: "
                                               "both transports speak TLS only)")
    tls_key_file: Path | None = setting(None, "TLS: the PEM private key")
    tls_client_ca_file: Path | None = setting(None, "mutual TLS: clients must present a "
                                                    "certificate this CA signed")
    device: str = setting("cpu", "torch device")
    # what runs the networks (ragdp.runtime): auto measures the built engines per batch bucket
    # at start-up and keeps the fastest; exports and the measured table are cached in cache_dir
    backend: str = setting("auto", "network engine (ragdp.runtime.KINDS): auto measures the "
                                   "built engines per batch bucket and keeps the fastest")
    precision: str = setting("f32", "f32, bf16 (OpenVINO) or f16 (cudagraph)")
    cache_dir: Path | None = setting(None, "where engine exports and measured tables are "
                                           "cached (unset: $XDG_CACHE_HOME/ragdp, else "
                                           "~/.cache/ragdp)")
    # ready on the eager network at once, the engines built and swapped in while serving
    # (service/engines.py): a restart is back in seconds instead of ~15 s
    fast_start: bool = setting(True, "ready on the eager network at once, the engines built "
                                     "and swapped in while serving (off: ready once built)")
    # python -m service as a supervisor (service/supervisor.py): a parent that has imported
    # everything and loaded the bundles forks the serving process and forks another at once
    # when it dies (kill -9 -> ready in ~1 s instead of the imports' 3-5 s)
    supervise: bool = setting(True, "a supervisor forks the serving process and forks another "
                                    "at once when it dies (off: one process)")
    log_level: str = setting("info", "debug, info, warning or error")
    shutdown_grace_s: float = setting(5.0, "graceful-stop budget: queued requests run for up "
                                           "to this after SIGTERM", ge=0)

    @field_validator("api_key", "admin_key")
    @classmethod
    def _empty_key_is_none(cls, v: str | None) -> str | None:
        return v or None

    @model_validator(mode="after")
    def _keys_and_tls(self) -> Settings:
        if self.admin_key and self.api_key and self.admin_key == self.api_key:
            raise ValueError("RAGDP_ADMIN_KEY must differ from RAGDP_API_KEY (a robot's key "
                             "must not grow the knowledge base)")
        if (self.tls_cert_file is None) != (self.tls_key_file is None):
            raise ValueError("TLS needs both RAGDP_TLS_CERT_FILE and RAGDP_TLS_KEY_FILE")
        if self.tls_client_ca_file is not None and self.tls_cert_file is None:
            raise ValueError("RAGDP_TLS_CLIENT_CA_FILE (mutual TLS) needs the server's own "
                             "certificate (RAGDP_TLS_CERT_FILE, RAGDP_TLS_KEY_FILE)")
        for name in ("tls_cert_file", "tls_key_file", "tls_client_ca_file"):
            path = getattr(self, name)
            if path is not None and not path.is_file():
                raise ValueError(f"RAGDP_{name.upper()}: no file at {path}")
        return self

    @property
    def tls(self) -> bool:
        return self.tls_cert_file is not None

    @field_validator("backend")
    @classmethod
    def _known_backend(cls, v: str) -> str:
        from ragdp.runtime import KINDS
        if v not in KINDS:
            raise ValueError(f"unknown backend {v!r}; choose one of {', '.join(KINDS)}")
        return v

    @field_validator("precision")
    @classmethod
    def _known_precision(cls, v: str) -> str:
        from ragdp.runtime import PRECISIONS
        if v not in PRECISIONS:
            raise ValueError(f"unknown precision {v!r}; choose one of {', '.join(PRECISIONS)}")
        return v

    @property
    def bundle_refs(self) -> list[BundleRef]:
        return self.bundles or [BundleRef(path=p) for p in DEFAULT_BUNDLES]

    @property
    def cache_path(self) -> Path:
        """Where backend exports and measurements are cached (RAGDP_CACHE_DIR, else the user's
        cache directory)."""
        if self.cache_dir is not None:
            return self.cache_dir
        base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
        return Path(base) / "ragdp"


_ENV_FIELDS = {name: f"{ENV_PREFIX}{name.upper()}" for name in Settings.model_fields}


def from_env(environ: Mapping[str, str] | None = None) -> dict:
    """Raw values from RAGDP_* variables (RAGDP_BUNDLES is a comma-separated [NAME=]DIR list)."""
    environ = os.environ if environ is None else environ
    raw: dict = {}
    for field, var in _ENV_FIELDS.items():
        value = environ.get(var)
        if value is None or value == "":
            continue
        if field == "bundles":
            raw[field] = [BundleRef.parse(p.strip()) for p in value.split(",") if p.strip()]
        else:
            raw[field] = value
    return raw


def flag(name: str) -> str:
    return "--" + ("bundle" if name == "bundles" else name.replace("_", "-"))


def _shown(name: str, info) -> str:
    if name == "bundles":
        return ", ".join(str(p.relative_to(ROOT)) for p in DEFAULT_BUNDLES) + " (every shipped one)"
    default = info.get_default(call_default_factory=True)
    if isinstance(default, bool):
        return "on" if default else "off"
    return "unset" if default is None else str(default)


def parser() -> argparse.ArgumentParser:
    """`python -m service`'s flags: one per Settings field but the SECRETS, derived from the
    field (its name, description and default); a flag not given stays out of the namespace, so
    the environment and then the default apply."""
    ap = argparse.ArgumentParser(
        prog="python -m service",
        usage="%(prog)s [--bundle [NAME=]DIR ...] [--FLAG VALUE ...]   (every flag: --help)",
        description="Serve ragdp policy bundles over HTTP and gRPC. Every flag can also be set "
                    "with an environment variable (RAGDP_<FLAG>, e.g. RAGDP_MAX_BATCH); a flag "
                    "wins over the variable, which wins over the default.",
        epilog="Keys are read from the environment only, so that they never show in `ps`: "
               + ", ".join(f"{_ENV_FIELDS[n]} ({Settings.model_fields[n].description})"
                           for n in sorted(SECRETS)) + ".",
        argument_default=argparse.SUPPRESS)
    for name, info in Settings.model_fields.items():
        if name in SECRETS:
            ap.add_argument(flag(name), nargs="?", action=_EnvOnly, help=argparse.SUPPRESS)
            continue
        text = (f"{info.description} [{_ENV_FIELDS[name]}; default: {_shown(name, info)}]"
                ).replace("%", "%%")
        if name == "bundles":
            ap.add_argument(flag(name), dest=name, action="append", metavar="[NAME=]DIR",
                            help=text)
        elif info.annotation is bool:
            ap.add_argument(flag(name), dest=name, action=argparse.BooleanOptionalAction,
                            help=text)
        else:
            ap.add_argument(flag(name), dest=name, metavar=_metavar(name, info), help=text)
    return ap


class _EnvOnly(argparse.Action):
    """A key given as a flag: refused with where it goes instead (and the value is not echoed)."""

    def __call__(self, parser, namespace, values, option_string=None):
        var = _ENV_FIELDS[self.dest]
        parser.exit(2, f"{parser.prog}: error: {option_string} is not a flag: keys are read "
                       f"from {var} only, so that they never show in `ps`\n")


def _metavar(name: str, info) -> str:
    kind = next((t for t in (int, float, Path) if t in (info.annotation,
                                                        *typing.get_args(info.annotation))), str)
    if kind is Path:
        return "DIR" if name.endswith("_dir") else "FILE"
    if kind is float:
        return "MS" if name.endswith("_ms") else "SECONDS" if name.endswith("_s") else "X"
    return "N" if kind is int else name.rpartition("_")[2].upper()


def load_settings(argv: list[str] | None = None,
                  environ: Mapping[str, str] | None = None) -> Settings:
    """Settings from flags, then the environment, then defaults; exits with a message on
    invalid values."""
    ap = parser()
    args = ap.parse_args(argv)
    raw = from_env(environ)
    for key, value in vars(args).items():
        raw[key] = [BundleRef.parse(v) for v in value] if key == "bundles" else value
    try:
        return Settings(**raw)
    except ValidationError as e:
        lines = [f"  {_ENV_FIELDS.get(str(err['loc'][0]), err['loc'][0])} / "
                 f"--{str(err['loc'][0]).replace('_', '-')}: {err['msg']}" if err["loc"] else
                 f"  {err['msg'].removeprefix('Value error, ')}" for err in e.errors()]
        ap.exit(2, f"{ap.prog}: error: invalid settings:\n" + "\n".join(lines) + "\n")
        raise  # unreachable

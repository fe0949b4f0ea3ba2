"""Server settings: command-line flags over RAGDP_* environment variables over defaults."""

from __future__ import annotations

import argparse
import os
from collections.abc import Mapping
from pathlib import Path

from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from ragdp_wire.contract import MAX_IMAGE_BYTES, MAX_IMAGE_PIXELS

ROOT = Path(__file__).resolve().parents[1]
# The shipped default bundle, served when no bundle is named.
DEFAULT_BUNDLE = ROOT / "models" / "square_ph"
ENV_PREFIX = "RAGDP_"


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


class Settings(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid")

    bundles: list[BundleRef] = Field(default_factory=list)
    host: str = "127.0.0.1"
    http_port: int = Field(8000, ge=0, le=65535)
    grpc_port: int = Field(50051, ge=0, le=65535)
    api_key: str | None = None
    # admin calls (growing a knowledge base): off unless set (RAGDP_ADMIN_KEY; no flag)
    admin_key: str | None = None
    max_admin_body_bytes: int = Field(64 << 20, ge=1024)     # an admin call's body limit
    admin_nice: int = Field(10, ge=0, le=19)         # niceness of the knowledge-base builder
    max_batch: int = Field(16, ge=1, le=1024)        # requests merged into one forward pass
    max_wait_ms: float = Field(5.0, ge=0, le=1000)   # longest wait for expected company
    queue_size: int = Field(64, ge=1)                # waiting requests before 503
    workers: int = Field(1, ge=1, le=64)             # inference threads
    torch_threads: int = Field(1, ge=1, le=256)      # intra-op threads (1: fastest here)
    max_body_bytes: int = Field(1 << 20, ge=1024)    # HTTP body and gRPC message limit
    max_nfe: int = Field(200, ge=1)                  # network evaluations one request may cost
    # image policies: pixels (H x W) of one camera frame, bytes of one base64 PNG / JPEG frame
    max_image_pixels: int = Field(MAX_IMAGE_PIXELS, ge=1)
    max_image_bytes: int = Field(MAX_IMAGE_BYTES, ge=1)
    max_sessions: int = Field(4096, ge=1)            # warm-start sessions kept (LRU)
    max_sessions_per_caller: int = Field(256, ge=1)  # of which one caller may hold
    session_ttl_s: float = Field(60.0, gt=0)         # a session unused this long is forgotten
    # HTTP connection limits (service/connections.py): a client that sends nothing, or its
    # headers or body too slowly (total deadlines), is disconnected (slowloris); an idle
    # kept-alive connection is closed; at the connection limits the longest-waiting
    # connection gives way
    header_timeout_s: float = Field(10.0, gt=0)
    body_timeout_s: float = Field(10.0, gt=0)
    admin_body_timeout_s: float = Field(120.0, gt=0)
    keep_alive_s: float = Field(5.0, gt=0)
    max_header_bytes: int = Field(16384, ge=1024)
    max_connections: int = Field(8192, ge=1)
    max_connections_per_client: int = Field(128, ge=1)
    # TLS (both transports): certificate chain and key files (PEM); with a client CA file,
    # clients must present a certificate it signed (mutual TLS)
    tls_cert_file: Path | None = None
    tls_key_file: Path | None = None
    tls_client_ca_file: Path | None = None
    device: str = "cpu"
    # what runs the networks (ragdp.runtime): auto measures the built engines per batch bucket
    # at start-up and keeps the fastest; exports and the measured table are cached in cache_dir
    backend: str = "auto"
    precision: str = "f32"
    cache_dir: Path | None = None
    # ready on the eager network at once, the engines built and swapped in while serving
    # (service/engines.py): a restart is back in seconds instead of ~15 s
    fast_start: bool = True
    # python -m service as a supervisor (service/supervisor.py): a parent that has imported
    # everything and loaded the bundles forks the serving process and forks another at once
    # when it dies (kill -9 -> ready in ~1 s instead of the imports' 3-5 s)
    supervise: bool = True
    log_level: str = "info"
    shutdown_grace_s: float = Field(5.0, ge=0)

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
        return self.bundles or [BundleRef(path=DEFAULT_BUNDLE)]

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


def parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(
        prog="python -m service",
        description="Serve ragdp policy bundles over HTTP and gRPC. Every flag can also be set "
                    "with an environment variable (RAGDP_<FLAG>, e.g. RAGDP_MAX_BATCH).")
    ap.add_argument("--bundle", dest="bundles", action="append", metavar="[NAME=]DIR",
                    help=f"a bundle to serve (repeatable; env RAGDP_BUNDLES, comma-separated). "
                         f"Default: {DEFAULT_BUNDLE.relative_to(ROOT)}")
    ap.add_argument("--host", help="bind address (default 127.0.0.1)")
    ap.add_argument("--http-port", type=int, help="HTTP port (default 8000; 0 = any free)")
    ap.add_argument("--grpc-port", type=int, help="gRPC port (default 50051; 0 = any free)")
    ap.add_argument("--max-batch", type=int, help="max requests per batch (default 16)")
    ap.add_argument("--max-wait-ms", type=float, help="max batching wait (default 5 ms)")
    ap.add_argument("--queue-size", type=int, help="max waiting requests (default 64)")
    ap.add_argument("--workers", type=int, help="inference threads (default 1)")
    ap.add_argument("--torch-threads", type=int, help="torch intra-op threads (default 1)")
    ap.add_argument("--max-body-bytes", type=int, help="request size limit (default 1 MiB)")
    ap.add_argument("--max-nfe", type=int,
                    help="network evaluations one request may cost (default 200)")
    ap.add_argument("--device", help="torch device (default cpu)")
    ap.add_argument("--backend", help="network engine: auto (default), eager, torch, compile, "
                                      "onnxruntime, openvino, cudagraph (GPU)")
    ap.add_argument("--precision", help="f32 (default), bf16 (OpenVINO) or f16 (cudagraph)")
    ap.add_argument("--cache-dir", type=Path, help="where backend exports are cached "
                                                   "(default ~/.cache/ragdp)")
    ap.add_argument("--log-level", help="debug, info, warning, error (default info)")
    # no --api-key flag on purpose: a key on the command line shows in `ps`; use RAGDP_API_KEY
    # (and RAGDP_ADMIN_KEY for the admin calls)
    return ap


def load_settings(argv: list[str] | None = None,
                  environ: Mapping[str, str] | None = None) -> Settings:
    """Settings from flags, then the environment, then defaults; exits with a message on
    invalid values."""
    ap = parser()
    args = ap.parse_args(argv)
    raw = from_env(environ)
    for key, value in vars(args).items():
        if value is None:
            continue
        raw[key] = [BundleRef.parse(v) for v in value] if key == "bundles" else value
    try:
        return Settings(**raw)
    except ValidationError as e:
        lines = [f"  {_ENV_FIELDS.get(str(err['loc'][0]), err['loc'][0])} / "
                 f"--{str(err['loc'][0]).replace('_', '-')}: {err['msg']}" if err["loc"] else
                 f"  {err['msg'].removeprefix('Value error, ')}" for err in e.errors()]
        ap.error("invalid settings:\n" + "\n".join(lines))
        raise  # unreachable

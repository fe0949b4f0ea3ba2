"""The adversarial probe of issue 34, repeatable: every attack against a real `python -m service`
while a robot calls it, and what the robot gets.

    python -m bench.attack [--bundle models/square_ph] [--seconds 15] [--scenario NAME ...]
        [--out bench/results/attack.json]

Per scenario the attack starts in processes of its own (so that it competes for the machine
as a remote attacker's traffic would, not for this process's GIL), ramps for 2 s, then runs
for `--seconds` while:

- an HTTP robot calls `POST /act` at 20 Hz on one kept-alive connection (the bundle's default
  request on a knowledge-base window; a call that takes longer than 50 ms delays the next);
- a gRPC robot does the same on one channel;
- an orchestrator probes `/healthz` every 0.5 s on a fresh connection.

Reported per scenario: each robot's answers per second against the baseline's (target
>= 95 %), p50 / p99 and p99 over the baseline's (target <= 3x), /healthz failures (target 0),
the serving process's open files and RSS (start, peak), its log growth per minute (target
< 1 MB/min under the malformed-protobuf flood), and what the attack sent and got back.

Scenarios on the plain server (`baseline` first):
- `invalid_values`: one connection in a loop posting `{"observation": [["a"] * 120000] * 2}`
  (960 KB); `invalid_values_2`: two such connections; `invalid_values_80k`: the 80 KB version;
- `slow_headers`, `body_trickle`, `idle`, `huge_header`: bench.slowloris's (1030 sockets;
  8 for huge_header);
- `big_body`: 50 MB bodies in a loop (declared, then streamed without a length);
- `bad_json`: nested, NaN and huge-number JSON in a loop;
- `grpc_malformed`: `b"\\x12\\xff\\xff\\xff\\xff\\x07\\x00"` to Act in a loop (2 processes);
- `grpc_huge_shape`: an ActRequest whose tensor claims shape [2^62, 2^62, 0], in a loop.

On a TLS server (its own baseline, `tls_baseline`, the robots over https:// and grpcs://):
- `tls_silent`: ~650 TCP connections per second that never send a byte (3 processes).
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import json
import multiprocessing as mp
import os
import socket
import tempfile
import threading
import time
from collections import Counter
from pathlib import Path

import grpc
import httpx
import numpy as np

from bench.common import machine, write_json
from bench.serving import Process, default_request
from ragdp.errors import cli
from ragdp_wire.v1 import policy_pb2 as pb
from ragdp_wire.v1 import policy_pb2_grpc as pb_grpc

HZ = 20.0
RAMP_S = 2.0
GARBAGE = b"\x12\xff\xff\xff\xff\x07\x00"
PLAIN = ("baseline", "invalid_values", "invalid_values_2", "invalid_values_80k",
         "slow_headers", "body_trickle", "idle", "huge_header", "big_body", "bad_json",
         "grpc_malformed", "grpc_huge_shape")
TLS = ("tls_baseline", "tls_silent")
SLOWLORIS = {"slow_headers", "body_trickle", "idle", "huge_header"}


# -- the attackers (each in a process of its own) ----------------------------------------------
def _invalid_values(stop, out, url: str, size: int) -> None:
    body = json.dumps({"observation": [["a"] * size] * 2}, separators=(",", ":")).encode()
    got = Counter()
    with httpx.Client(base_url=url, timeout=30) as client:
        while not stop.is_set():
            try:
                got[client.post("/act", content=body, headers={
                    "content-type": "application/json"}).status_code] += 1
            except httpx.HTTPError as e:
                got[type(e).__name__] += 1
    out.put(dict(got))


def _big_body(stop, out, url: str) -> None:
    got = Counter()
    mb50 = 50 << 20

    def stream():
        chunk = b" " * (1 << 20)
        for _ in range(50):
            yield chunk
    def declared() -> str:
        """Headers that declare 50 MB, then 1 KB of it: the server's answer's status (httpx
        would refuse to send a body shorter than its length)."""
        host, port = url.split("://")[1].rsplit(":", 1)
        with socket.create_connection((host, int(port)), timeout=30) as sock:
            sock.sendall(f"POST /act HTTP/1.1\r\nhost: {host}\r\ncontent-type: "
                         f"application/json\r\ncontent-length: {mb50}\r\n\r\n".encode()
                         + b" " * 1024)
            line = sock.makefile("rb").readline().split()
            return line[1].decode() if len(line) > 1 else "closed"
    with httpx.Client(base_url=url, timeout=30) as client:
        while not stop.is_set():
            try:
                got[declared()] += 1
            except OSError as e:
                got[type(e).__name__] += 1
            try:
                got[str(client.post("/act", content=stream()).status_code)] += 1
            except httpx.HTTPError as e:
                got[type(e).__name__] += 1
    out.put(dict(got))


def _bad_json(stop, out, url: str) -> None:
    bodies = [b"[" * 100_000 + b"]" * 100_000, b'{"observation": [[NaN, Infinity]]}',
              b'{"observation": [[' + b"9" * 100_000 + b"]]}",
              b'{"observation": {"a": ' * 5000 + b"1" + b"}" * 5000]
    got = Counter()
    with httpx.Client(base_url=url, timeout=30) as client:
        while not stop.is_set():
            for body in bodies:
                try:
                    got[client.post("/act", content=body, headers={
                        "content-type": "application/json"}).status_code] += 1
                except httpx.HTTPError as e:
                    got[type(e).__name__] += 1
    out.put(dict(got))


def _grpc_loop(stop, out, target: str, message: bytes) -> None:
    got = Counter()
    with grpc.insecure_channel(target) as ch:
        call = ch.unary_unary("/ragdp.v1.PolicyService/Act", request_serializer=lambda b: b,
                              response_deserializer=lambda b: b)
        while not stop.is_set():
            try:
                call(message, timeout=10)
                got["OK"] += 1
            except grpc.RpcError as e:
                got[e.code().name] += 1
    out.put(dict(got))


def _huge_shape() -> bytes:
    return pb.ActRequest(flat=pb.Tensor(shape=[2 ** 62, 2 ** 62, 0])).SerializeToString()


def _slowloris(stop, out, kind: str, port: int) -> None:
    from bench.slowloris import Stats, attack
    stats, done = Stats(), threading.Event()
    t = threading.Thread(target=attack, args=(kind, port, 1030, done, stats))
    t.start()
    stop.wait()
    done.set()
    t.join(60)
    out.put({"opened": stats.opened, "closed_by_server": stats.closed,
             "held_max": stats.held_max})


def _tls_silent(stop, out, port: int, rate: float) -> None:
    """Connect `rate` times a second, send nothing, hold each socket until the server closes
    it (or the attack ends)."""
    async def main() -> dict:
        opened = closed = failed = held = held_max = 0
        tasks = set()
        loop = asyncio.get_running_loop()

        async def one() -> None:
            nonlocal opened, closed, failed, held, held_max
            try:
                reader, writer = await asyncio.open_connection("127.0.0.1", port)
            except OSError:
                failed += 1
                return
            opened += 1
            held += 1
            held_max = max(held_max, held)
            try:
                if not await reader.read(1):
                    closed += 1
            except OSError:
                closed += 1
            finally:
                held -= 1
                writer.close()

        start, n = loop.time(), 0
        while not stop.is_set():
            n += 1
            t = asyncio.create_task(one())
            tasks.add(t)
            t.add_done_callback(tasks.discard)
            await asyncio.sleep(max(0.0, start + n / rate - loop.time()))
        for t in list(tasks):
            t.cancel()
        await asyncio.gather(*tasks, return_exceptions=True)
        return {"opened": opened, "closed_by_server": closed, "connect_failed": failed,
                "held_max": held_max}
    _raise_nofile()
    out.put(asyncio.run(main()))


def _raise_nofile() -> None:
    import resource
    soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
    resource.setrlimit(resource.RLIMIT_NOFILE, (min(hard, 65536), hard))


def attackers(kind: str, url: str, target: str) -> list[tuple]:
    """(function, args) per attacking process of scenario `kind`."""
    port = int(url.rsplit(":", 1)[1])
    return {
        "invalid_values": [(_invalid_values, (url, 120_000))],
        "invalid_values_2": [(_invalid_values, (url, 120_000))] * 2,
        "invalid_values_80k": [(_invalid_values, (url, 10_000))],
        "big_body": [(_big_body, (url,))],
        "bad_json": [(_bad_json, (url,))],
        "grpc_malformed": [(_grpc_loop, (target, GARBAGE))] * 2,
        "grpc_huge_shape": [(_grpc_loop, (target, _huge_shape()))],
        "tls_silent": [(_tls_silent, (port, 650 / 3))] * 3,
        **{k: [(_slowloris, (k, port))] for k in SLOWLORIS},
    }.get(kind, [])


# -- the robots and the probe ------------------------------------------------------------------
def _paced(seconds: float, call) -> dict:
    """`call()` at HZ for `seconds` (a late call delays the next, no catch-up burst)."""
    lat, got = [], Counter()
    period = 1.0 / HZ
    start = time.monotonic()
    nxt = start
    while time.monotonic() - start < seconds:
        t = time.perf_counter()
        outcome = call()
        if outcome == "ok":
            lat.append((time.perf_counter() - t) * 1e3)
        got[outcome] += 1
        nxt = max(nxt + period, time.monotonic())
        time.sleep(max(0.0, nxt - time.monotonic()))
    elapsed = time.monotonic() - start
    return {"answers": len(lat), "per_s": len(lat) / elapsed, "outcomes": dict(got),
            "p50_ms": float(np.percentile(lat, 50)) if lat else None,
            "p99_ms": float(np.percentile(lat, 99)) if lat else None}


def http_robot(url: str, body: bytes, seconds: float, verify, out: dict) -> None:
    with httpx.Client(base_url=url, timeout=10, verify=verify) as client:
        def call() -> str:
            try:
                r = client.post("/act", content=body, headers={"content-type":
                                                               "application/json"})
            except httpx.HTTPError as e:
                return type(e).__name__
            return "ok" if r.status_code == 200 else str(r.status_code)
        out.update(_paced(seconds, call))


def grpc_robot(target: str, message, seconds: float, credentials, out: dict) -> None:
    ch = grpc.secure_channel(target, credentials) if credentials else \
        grpc.insecure_channel(target)
    with ch:
        stub = pb_grpc.PolicyServiceStub(ch)

        def call() -> str:
            try:
                stub.Act(message, timeout=10)
            except grpc.RpcError as e:
                return e.code().name
            return "ok"
        out.update(_paced(seconds, call))


def prober(url: str, seconds: float, verify, proc: Process, log: Path, out: dict) -> None:
    got = Counter()
    pid = proc.serving_pid()
    fds, rss = [], []
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        try:
            got[str(httpx.get(f"{url}/healthz", timeout=5, verify=verify).status_code)] += 1
        except httpx.HTTPError as e:
            got[type(e).__name__] += 1
        for _ in range(5):
            with contextlib.suppress(OSError):
                fds.append(len(os.listdir(f"/proc/{pid}/fd")))
                rss.append(proc.rss_mib(pid))
            time.sleep(0.1)
    out.update(healthz=dict(got), fds_max=max(fds, default=None),
               rss_max_mib=max(rss, default=None))


# -- a scenario --------------------------------------------------------------------------------
def scenario(kind: str, proc: Process, target: str, body: bytes, message, seconds: float,
             verify, credentials, log: Path) -> dict:
    ctx = mp.get_context("spawn")
    stop, results = ctx.Event(), ctx.Queue()
    procs = [ctx.Process(target=fn, args=(stop, results, *args), daemon=True)
             for fn, args in attackers(kind, proc.url, target)]
    pid = proc.serving_pid()
    fds0 = len(os.listdir(f"/proc/{pid}/fd"))
    rss0 = proc.rss_mib(pid)
    for p in procs:
        p.start()
    if procs:
        time.sleep(RAMP_S)
    log0, t0 = log.stat().st_size, time.monotonic()
    robot, grobot, probe = {}, {}, {}
    threads = [threading.Thread(target=http_robot, args=(proc.url, body, seconds, verify,
                                                         robot)),
               threading.Thread(target=grpc_robot, args=(target, message, seconds,
                                                         credentials, grobot)),
               threading.Thread(target=prober, args=(proc.url, seconds, verify, proc, log,
                                                     probe))]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    log_mb_per_min = (log.stat().st_size - log0) / 1e6 / ((time.monotonic() - t0) / 60)
    stop.set()
    sent = []
    for _ in procs:
        try:
            sent.append(results.get(timeout=90))
        except Exception:  # noqa: BLE001 - an attacker that did not report: its count unknown
            sent.append(None)
    for p in procs:
        p.join(30)
        if p.is_alive():
            p.terminate()
    time.sleep(1.0)
    return {"http_robot": robot, "grpc_robot": grobot, "healthz": probe["healthz"],
            "server": {"fds_start": fds0, "fds_max": probe["fds_max"], "rss_start_mib": rss0,
                       "rss_max_mib": probe["rss_max_mib"],
                       "log_mb_per_min": log_mb_per_min},
            "attack": sent}


def verdict(run: dict, base: dict) -> dict:
    """Issue 34's targets against the scenario's baseline."""
    out = {}
    for robot in ("http_robot", "grpc_robot"):
        r, b = run[robot], base[robot]
        rate = r["per_s"] / b["per_s"] if b["per_s"] else None
        p99 = r["p99_ms"] / b["p99_ms"] if r["p99_ms"] and b["p99_ms"] else None
        out[robot] = {"answer_rate_vs_baseline": rate, "p99_over_baseline": p99,
                      "ok": rate is not None and rate >= 0.95 and p99 is not None
                      and p99 <= 3.0}
    fails = sum(v for k, v in run["healthz"].items() if k != "200")
    out["healthz_failures"] = fails
    out["log_ok"] = run["server"]["log_mb_per_min"] < 1.0
    out["ok"] = all(out[r]["ok"] for r in ("http_robot", "grpc_robot")) and fails == 0 \
        and out["log_ok"]
    return out


def _pki(d: Path) -> dict:
    """A CA and a server certificate for 127.0.0.1 in `d` (the TLS scenarios)."""
    import datetime
    import ipaddress

    from cryptography import x509
    from cryptography.hazmat.primitives import hashes, serialization
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import NameOID
    now = datetime.datetime.now(datetime.UTC)
    name = lambda cn: x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, cn)])  # noqa: E731
    ca_key, key = ec.generate_private_key(ec.SECP256R1()), ec.generate_private_key(
        ec.SECP256R1())
    ca = (x509.CertificateBuilder().subject_name(name("bench CA")).issuer_name(name("bench CA"))
          .public_key(ca_key.public_key()).serial_number(1).not_valid_before(now)
          .not_valid_after(now + datetime.timedelta(days=1))
          .add_extension(x509.BasicConstraints(ca=True, path_length=None), critical=True)
          .sign(ca_key, hashes.SHA256()))
    leaf = (x509.CertificateBuilder().subject_name(name("127.0.0.1")).issuer_name(ca.subject)
            .public_key(key.public_key()).serial_number(2).not_valid_before(now)
            .not_valid_after(now + datetime.timedelta(days=1))
            .add_extension(x509.SubjectAlternativeName(
                [x509.IPAddress(ipaddress.ip_address("127.0.0.1"))]), critical=False)
            .sign(ca_key, hashes.SHA256()))
    pem = serialization.Encoding.PEM
    (d / "ca.crt").write_bytes(ca.public_bytes(pem))
    (d / "server.crt").write_bytes(leaf.public_bytes(pem))
    (d / "server.key").write_bytes(key.private_bytes(
        pem, serialization.PrivateFormat.PKCS8, serialization.NoEncryption()))
    return {"RAGDP_TLS_CERT_FILE": str(d / "server.crt"),
            "RAGDP_TLS_KEY_FILE": str(d / "server.key")}


def table(result: dict) -> str:
    """The runs as the Markdown table docs/serving.md shows."""
    rows = ["| scenario | HTTP robot: answers/s, vs baseline | p50 / p99 ms (p99 x) | gRPC robot: "
            "answers/s, vs baseline | p50 / p99 ms (p99 x) | `/healthz` fails | fds / RSS MiB "
            "peak | log MB/min | ok |", "|" + "---|" * 9]
    for kind, r in result["runs"].items():
        v, cells = r["verdict"], []
        for robot in ("http_robot", "grpc_robot"):
            x, w = r[robot], v[robot]
            rate = w["answer_rate_vs_baseline"]
            cells.append(f"{x['per_s']:.1f} ({100 * rate:.1f} %)" if rate is not None else "0")
            p99x = w["p99_over_baseline"]
            cells.append(f"{x['p50_ms']:.1f} / {x['p99_ms']:.1f} ({p99x:.2f}x)"
                         if x.get("p99_ms") and p99x else "-")
        rows.append(f"| {kind} | {' | '.join(cells)} | {v['healthz_failures']} | "
                    f"{r['server']['fds_max']} / {r['server']['rss_max_mib']:.0f} | "
                    f"{r['server']['log_mb_per_min']:.3f} | {'yes' if v['ok'] else '**no**'} |")
    return "\n".join(rows) + "\n"


@cli("python -m bench.attack")
def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(prog="python -m bench.attack", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--bundle", default="models/square_ph")
    ap.add_argument("--seconds", type=float, default=15.0)
    ap.add_argument("--scenario", action="append", choices=PLAIN + TLS,
                    help="scenarios to run (default: all; each server's baseline always runs)")
    ap.add_argument("--backend", default="auto")
    ap.add_argument("--out", type=Path, default=Path("bench/results/attack.json"))
    args = ap.parse_args(argv)
    _raise_nofile()
    _, served, _, body, message = default_request(args.bundle)
    wanted = set(args.scenario or PLAIN + TLS)
    result: dict = {"machine": machine(), "bundle": args.bundle, "policy": served,
                    "seconds": args.seconds, "hz": HZ, "runs": {}}
    tmp = Path(tempfile.mkdtemp(prefix="ragdp-attack-"))
    for group in (PLAIN, TLS):
        kinds = [k for k in group if k == group[0] or k in wanted]
        if len(kinds) == 1 and group[0] not in wanted:
            continue
        env = {"RAGDP_BACKEND": args.backend, "RAGDP_TORCH_THREADS": "1",
               "RAGDP_LOG_LEVEL": "info"}
        verify, credentials = True, None
        if group is TLS:
            env.update(_pki(tmp))
            import ssl
            verify = ssl.create_default_context(cafile=str(tmp / "ca.crt"))
            credentials = grpc.ssl_channel_credentials((tmp / "ca.crt").read_bytes())
        log = tmp / f"{group[0]}.log"
        log.touch()
        proc = Process(["service", "--bundle", str(Path(args.bundle).resolve())], env,
                       log=log, scheme="https" if group is TLS else "http", verify=verify)
        target = f"127.0.0.1:{proc.grpc}"
        try:
            base = None
            for kind in kinds:
                r = scenario(kind, proc, target, body, message, args.seconds, verify,
                             credentials, log)
                base = base or r
                r["verdict"] = verdict(r, base)
                result["runs"][kind] = r
                h, g, v = r["http_robot"], r["grpc_robot"], r["verdict"]
                print(f"{kind:19s} http {h['per_s']:5.1f}/s p99 {h['p99_ms'] or float('nan'):6.1f}"
                      f" ms ({v['http_robot']['p99_over_baseline'] or float('nan'):4.1f}x) | "
                      f"grpc {g['per_s']:5.1f}/s p99 {g['p99_ms'] or float('nan'):6.1f} ms "
                      f"({v['grpc_robot']['p99_over_baseline'] or float('nan'):4.1f}x) | "
                      f"healthz {r['healthz']} | fds {r['server']['fds_max']} rss "
                      f"{r['server']['rss_max_mib']:.0f} MiB log "
                      f"{r['server']['log_mb_per_min']:.3f} MB/min | "
                      f"{'ok' if v['ok'] else 'FAILS'}", flush=True)
        finally:
            proc.close()
    result["all_ok"] = all(r["verdict"]["ok"] for r in result["runs"].values())
    write_json(args.out, result)
    md = args.out.with_suffix(".md")
    md.write_text(table(result))
    print(f"wrote {args.out} and {md}")


if __name__ == "__main__":
    main()

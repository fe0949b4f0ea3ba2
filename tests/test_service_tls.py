"""TLS on both transports, on loopback with certificates made here (a CA, the server's
certificate for 127.0.0.1, a client certificate, and a stranger's CA): the robot client over
https:// and grpcs:// trusts the CA it is given, refuses a server whose certificate another CA
signed (at once, no retries), and presents its certificate when the server requires one
(mutual TLS)."""

from __future__ import annotations

import datetime
import ipaddress
import ssl
import time
from pathlib import Path

import httpx
import numpy as np
import pytest
from cryptography import x509
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import NameOID
from test_service_support import flat, running, windows

from ragdp_client import RemoteError, RequestRejected, RetryPolicy, Tls, connect
from ragdp_wire import contract as c

EDM = "square_ph-edm"
QUICK = RetryPolicy(budget_s=2.0)


def _name(cn: str) -> x509.Name:
    return x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, cn)])


def _write(path: Path, key, cert) -> None:
    path.with_suffix(".key").write_bytes(key.private_bytes(
        serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
        serialization.NoEncryption()))
    path.with_suffix(".crt").write_bytes(cert.public_bytes(serialization.Encoding.PEM))


def make_ca(path: Path, cn: str):
    key = ec.generate_private_key(ec.SECP256R1())
    now = datetime.datetime.now(datetime.UTC)
    cert = (x509.CertificateBuilder().subject_name(_name(cn)).issuer_name(_name(cn))
            .public_key(key.public_key()).serial_number(x509.random_serial_number())
            .not_valid_before(now - datetime.timedelta(minutes=5))
            .not_valid_after(now + datetime.timedelta(days=1))
            .add_extension(x509.BasicConstraints(ca=True, path_length=None), critical=True)
            .add_extension(x509.KeyUsage(
                digital_signature=True, key_cert_sign=True, crl_sign=True,
                content_commitment=False, key_encipherment=False, data_encipherment=False,
                key_agreement=False, encipher_only=False, decipher_only=False), critical=True)
            .sign(key, hashes.SHA256()))
    _write(path, key, cert)
    return key, cert


def make_leaf(path: Path, ca, cn: str, server: bool) -> None:
    ca_key, ca_cert = ca
    key = ec.generate_private_key(ec.SECP256R1())
    now = datetime.datetime.now(datetime.UTC)
    b = (x509.CertificateBuilder().subject_name(_name(cn)).issuer_name(ca_cert.subject)
         .public_key(key.public_key()).serial_number(x509.random_serial_number())
         .not_valid_before(now - datetime.timedelta(minutes=5))
         .not_valid_after(now + datetime.timedelta(days=1))
         .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
         .add_extension(x509.ExtendedKeyUsage(
             [x509.oid.ExtendedKeyUsageOID.SERVER_AUTH if server
              else x509.oid.ExtendedKeyUsageOID.CLIENT_AUTH]), critical=False)
         .add_extension(x509.AuthorityKeyIdentifier.from_issuer_public_key(
             ca_key.public_key()), critical=False))
    if server:
        b = b.add_extension(x509.SubjectAlternativeName([
            x509.DNSName("localhost"), x509.IPAddress(ipaddress.ip_address("127.0.0.1"))]),
            critical=False)
    _write(path, key, b.sign(ca_key, hashes.SHA256()))


@pytest.fixture(scope="module")
def pki(tmp_path_factory) -> Path:
    d = tmp_path_factory.mktemp("pki")
    ca = make_ca(d / "ca", "ragdp test CA")
    make_ca(d / "other", "someone else's CA")
    make_leaf(d / "server", ca, "127.0.0.1", server=True)
    make_leaf(d / "robot", ca, "robot-7", server=False)
    return d


@pytest.fixture(scope="module")
def obs(square_demos) -> np.ndarray:
    return flat(windows(square_demos, 1)[0])


def _tls_settings(pki: Path, mutual: bool = False) -> dict:
    kw = {"tls_cert_file": pki / "server.crt", "tls_key_file": pki / "server.key"}
    if mutual:
        kw["tls_client_ca_file"] = pki / "ca.crt"
    return kw


def _act(transport, obs) -> c.ActResponse:
    try:
        return transport.act(c.ActRequest(observation=obs, policy=EDM, sampler="ragdp-sde",
                                          num_steps=1, seed=3))
    finally:
        transport.close()


def test_https_and_grpcs_with_the_servers_ca(tiny_bundle, pki, obs):
    with running(tiny_bundle, **_tls_settings(pki)) as srv:
        assert srv.http_url.startswith("https://")
        tls = Tls(ca_file=str(pki / "ca.crt"))
        a = _act(connect(srv.http_url, tls=tls), obs)
        b = _act(connect(f"grpcs://{srv.grpc_target}", tls=tls), obs)
        assert np.array_equal(a.actions, b.actions) and a.nfe == b.nfe == 1
        ca = ssl.create_default_context(cafile=str(pki / "ca.crt"))
        assert httpx.get(f"{srv.http_url}/healthz", verify=ca).status_code == 200
        # plain HTTP and gRPC are not served on the TLS ports
        with pytest.raises(RemoteError):
            _act(connect(srv.http_url.replace("https", "http"), retry=QUICK), obs)
        with pytest.raises(RemoteError):
            _act(connect(f"grpc://{srv.grpc_target}", retry=QUICK), obs)


def test_a_server_certificate_from_another_ca_is_refused_at_once(tiny_bundle, pki, obs):
    with running(tiny_bundle, **_tls_settings(pki)) as srv:
        wrong = Tls(ca_file=str(pki / "other.crt"))
        for url in (srv.http_url, f"grpcs://{srv.grpc_target}"):
            t = time.monotonic()
            with pytest.raises(RequestRejected, match="TLS"):
                _act(connect(url, tls=wrong, retry=RetryPolicy(budget_s=30)), obs)
            assert time.monotonic() - t < 10, url          # not retried for the budget


def test_mutual_tls_needs_a_client_certificate_from_the_ca(tiny_bundle, pki, obs):
    with running(tiny_bundle, **_tls_settings(pki, mutual=True)) as srv:
        anonymous = Tls(ca_file=str(pki / "ca.crt"))
        robot = Tls(ca_file=str(pki / "ca.crt"), client_cert=str(pki / "robot.crt"),
                    client_key=str(pki / "robot.key"))
        for url in (srv.http_url, f"grpcs://{srv.grpc_target}"):
            with pytest.raises(RemoteError):
                _act(connect(url, tls=anonymous, retry=QUICK), obs)
            assert _act(connect(url, tls=robot), obs).nfe == 1, url


def test_tls_settings_are_checked(pki):
    from pydantic import ValidationError

    from service.config import Settings
    with pytest.raises(ValidationError, match="both"):
        Settings(tls_cert_file=pki / "server.crt")
    with pytest.raises(ValidationError, match="no file"):
        Settings(tls_cert_file=pki / "missing.crt", tls_key_file=pki / "server.key")
    with pytest.raises(ValidationError, match="needs the server's own"):
        Settings(tls_client_ca_file=pki / "ca.crt")


def test_a_rollouts_knowledge_base_adds_go_over_the_clients_tls(tiny_bundle, pki, tmp_path,
                                                                  square_demos, monkeypatch,
                                                                  capsys):
    """`client.rollout --grow-kb` posts its episodes over the run's own transport: the TLS
    settings the rest of the client honours (here RAGDP_CA_FILE and a client certificate that
    a mutual-TLS server requires)."""
    import shutil

    import h5py
    from test_service_support import KEYS

    from client.rollout import GrowKB, RemoteAct
    bundle = tmp_path / "square_ph"
    shutil.copytree(tiny_bundle, bundle)
    with h5py.File(square_demos, "r") as f:
        g = f["data/demo_1"]
        obs = np.concatenate([np.asarray(g["obs"][k], np.float32) for k in KEYS], axis=1)
        actions = np.asarray(g["actions"], np.float32)
    obs[:, :3] += 0.05              # off the file's demonstrations
    with running(bundle, admin_key="A", **_tls_settings(pki, mutual=True)) as srv:
        grow = GrowKB(srv.http_url, "A", EDM, "square_ph", tuple(KEYS), (14, 3, 4, 2))

        def entries() -> int:
            robot = Tls(ca_file=str(pki / "ca.crt"), client_cert=str(pki / "robot.crt"),
                        client_key=str(pki / "robot.key"))
            t = connect(srv.http_url, tls=robot)
            try:
                return next(p.knowledge_base_entries for p in t.policies() if p.name == EDM)
            finally:
                t.close()

        def episode(seed: int) -> None:
            remote = RemoteAct(srv.http_url, None, 30.0, 2.0, EDM, c.SamplingRequest(), grow)
            try:
                remote.end_episode(seed, True, obs, actions)
            finally:
                remote.transport.close()

        before = entries()
        monkeypatch.setenv("RAGDP_CA_FILE", str(pki / "ca.crt"))
        episode(1)                          # no client certificate: refused, reported
        assert "seed 1 not added" in capsys.readouterr().err and entries() == before
        monkeypatch.setenv("RAGDP_CLIENT_CERT", str(pki / "robot.crt"))
        monkeypatch.setenv("RAGDP_CLIENT_KEY", str(pki / "robot.key"))
        episode(2)
        assert "not added" not in capsys.readouterr().err and entries() > before

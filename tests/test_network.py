"""Network exposure: a LocalCluster listens on loopback only, remote schedulers over TLS,
and bad cluster arguments fail fast with one line."""

from __future__ import annotations

import datetime
import ipaddress
import operator
import os
import socket
import subprocess
import sys
import time
from urllib.parse import urlparse

import dask
import numpy as np
import psutil
import pytest
from cryptography import x509
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID
from distributed import LocalCluster, Security

from mcalflow.cli import build_parser, main
from mcalflow.io import read_catalog
from mcalflow.pipeline.cluster import (
    CONNECT_TIMEOUT,
    ClusterConfigError,
    SchedulerUnreachableError,
    cluster_options,
    dashboard_warning,
    dask_client,
)

N = 16
#: seconds a refused TLS connection may take in these tests (dask_client's connect_timeout)
SHORT_TIMEOUT = 2.0


def _listening(pid: int) -> list[tuple[int, str, int]]:
    """(pid, ip, port) of every listening TCP socket and bound UDP socket of a process
    tree."""
    root = psutil.Process(pid)
    found = []
    for proc in [root, *root.children(recursive=True)]:
        for conn in proc.net_connections(kind="inet"):
            if conn.status == psutil.CONN_LISTEN or (conn.type == socket.SOCK_DGRAM
                                                    and conn.laddr):
                found.append((proc.pid, conn.laddr.ip, conn.laddr.port))
    return found


def _free_port() -> int:
    """A loopback port nothing listens on (bound then released)."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _name(common_name: str) -> x509.Name:
    return x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, common_name)])


def _certificate(subject: str, key, issuer: str, issuer_key, ca: bool) -> x509.Certificate:
    now = datetime.datetime.now(datetime.UTC)
    builder = (x509.CertificateBuilder()
               .subject_name(_name(subject)).issuer_name(_name(issuer))
               .public_key(key.public_key()).serial_number(x509.random_serial_number())
               .not_valid_before(now - datetime.timedelta(minutes=5))
               .not_valid_after(now + datetime.timedelta(days=1))
               .add_extension(x509.BasicConstraints(ca=ca, path_length=None), critical=True))
    if not ca:
        # scheduler and workers are servers and clients of each other; one certificate
        builder = builder.add_extension(
            x509.ExtendedKeyUsage([ExtendedKeyUsageOID.SERVER_AUTH,
                                   ExtendedKeyUsageOID.CLIENT_AUTH]), critical=False
        ).add_extension(
            x509.SubjectAlternativeName([x509.IPAddress(ipaddress.ip_address("127.0.0.1"))]),
            critical=False)
    return builder.sign(issuer_key, hashes.SHA256())


def _write_pem(path, obj) -> str:
    if isinstance(obj, x509.Certificate):
        data = obj.public_bytes(serialization.Encoding.PEM)
    else:
        data = obj.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                                 serialization.NoEncryption())
    path.write_bytes(data)
    return str(path)


@pytest.fixture(scope="module")
def pki(tmp_path_factory) -> dict[str, str]:
    """A cluster CA with node and client certificates, and a client certificate from
    another CA (which the scheduler must refuse). Values are PEM file paths."""
    d = tmp_path_factory.mktemp("pki")
    paths = {}
    for ca_name in ("cluster-ca", "other-ca"):
        ca_key = ec.generate_private_key(ec.SECP256R1())
        ca_cert = _certificate(ca_name, ca_key, ca_name, ca_key, ca=True)
        paths[ca_name] = _write_pem(d / f"{ca_name}.pem", ca_cert)
        leaves = ("node", "client") if ca_name == "cluster-ca" else ("rogue",)
        for leaf in leaves:
            key = ec.generate_private_key(ec.SECP256R1())
            paths[f"{leaf}-cert"] = _write_pem(
                d / f"{leaf}.pem", _certificate(leaf, key, ca_name, ca_key, ca=False))
            paths[f"{leaf}-key"] = _write_pem(d / f"{leaf}-key.pem", key)
    return paths


@pytest.fixture(scope="module")
def tls_scheduler(pki) -> str:
    """Address of a TLS-only scheduler with one worker thread, on loopback."""
    security = Security(
        require_encryption=True, tls_ca_file=pki["cluster-ca"],
        tls_scheduler_cert=pki["node-cert"], tls_scheduler_key=pki["node-key"],
        tls_worker_cert=pki["node-cert"], tls_worker_key=pki["node-key"],
        tls_client_cert=pki["client-cert"], tls_client_key=pki["client-key"])
    with LocalCluster(security=security, protocol="tls", host="127.0.0.1", n_workers=1,
                      threads_per_worker=1, processes=False, dashboard_address=None) as cluster:
        yield cluster.scheduler_address


@pytest.fixture(scope="module")
def meds_path(noisy_meds) -> str:
    return noisy_meds(N)


def _client_security(pki, cert="client") -> Security:
    return Security(require_encryption=True, tls_ca_file=pki["cluster-ca"],
                    tls_client_cert=pki[f"{cert}-cert"], tls_client_key=pki[f"{cert}-key"])


def _run_argv(meds_path, out, *cluster_args) -> list[str]:
    return ["run", meds_path, "--out", str(out), "--no-progress", *cluster_args]


def test_local_cluster_listens_on_loopback_only():
    with dask_client(quiet=True) as client:
        dashboard_port = urlparse(client.dashboard_link).port
        sockets = _listening(os.getpid())
        nprocs = len({pid for pid, _, _ in sockets})
        exposed = [s for s in sockets if not ipaddress.ip_address(s[1]).is_loopback]
    assert nprocs >= 3  # this process (scheduler, dashboard) and the two worker processes
    assert dashboard_port in {port for _, _, port in sockets}
    assert exposed == []


def test_dashboard_address_chooses_another_interface_with_a_warning(capsys):
    with dask_client(workers=1, dashboard_address="0.0.0.0:0", quiet=True) as client:
        dashboard_port = urlparse(client.dashboard_link).port
        bound = {(ip, port) for _, ip, port in _listening(os.getpid())}
    assert ("0.0.0.0", dashboard_port) in bound
    warnings = [line for line in capsys.readouterr().err.splitlines() if "warning" in line]
    assert len(warnings) == 1
    assert "0.0.0.0:0" in warnings[0] and "without authentication" in warnings[0]


_LAZY_DASHBOARD = """
import sys, urllib.error, urllib.request
from mcalflow.pipeline.cluster import dask_client
from mcalflow.pipeline.dask_dashboard import DASHBOARD_MODULE

def get(url):
    try:
        with urllib.request.urlopen(url, timeout=60) as r:
            return r.status, r.url, r.read().decode()
    except urllib.error.HTTPError as err:
        return err.code, url, ""

if __name__ == "__main__":
    with dask_client(workers=1, quiet=True) as client:
        link = client.dashboard_link
        print("started", DASHBOARD_MODULE in sys.modules, "bokeh" in sys.modules)
        print("health", get(link.replace("/status", "/health"))[0])
        print("still", DASHBOARD_MODULE in sys.modules)
        status, url, body = get(link)
        print("status", status, url == link, "bokeh" in body.lower(), "Task Stream" in body)
        status, url, _ = get(link.replace("/status", "/"))
        print("root", status, url == link)
        print("unknown", get(link.replace("/status", "/no-such-page"))[0])
        print("loaded", DASHBOARD_MODULE in sys.modules)
"""


def test_dask_dashboard_loads_on_the_first_page_viewed(tmp_path):
    """The LocalCluster starts without Bokeh (0.85 s of the driver's CPU); the first page
    request loads Dask's dashboard and gets it, at the address printed."""
    script = tmp_path / "lazy.py"
    script.write_text(_LAZY_DASHBOARD)
    out = subprocess.run([sys.executable, str(script)], capture_output=True, text=True,
                         timeout=300, check=True).stdout.splitlines()
    assert out == ["started False False", "health 200", "still False",
                   "status 200 True True True", "root 200 True", "unknown 404", "loaded True"]


@pytest.mark.parametrize("address", ["127.0.0.1:0", "localhost:8787", "[::1]:8787",
                                     "127.0.0.2:8787"])
def test_no_warning_on_loopback(address):
    assert dashboard_warning(address) is None


@pytest.mark.parametrize("address", [":8787", "0.0.0.0:8787", "[::]:0", "10.1.2.3:8787",
                                     "login01:8787"])
def test_warning_off_loopback(address):
    assert address in dashboard_warning(address)


@pytest.mark.parametrize("value", ["0", "-2"])
def test_workers_must_be_a_positive_integer(value, capsys):
    with pytest.raises(SystemExit) as exc:
        build_parser().parse_args(["run", "x.fits", "--out", "o", "--workers", value])
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert "--workers" in err and value in err


def test_unreachable_scheduler_is_one_error_line(meds_path, tmp_path, capsys):
    address = f"tcp://127.0.0.1:{_free_port()}"
    start = time.monotonic()
    rc = main(_run_argv(meds_path, tmp_path / "run", "--scheduler", address))
    elapsed = time.monotonic() - start
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2
    assert elapsed < CONNECT_TIMEOUT + 5  # "within ~10 s", planning the input included
    assert len(err) == 1
    assert err[0].startswith(f"mcalflow run: error: cannot reach the Dask scheduler at {address} (")


def test_tls_round_trip(tls_scheduler, pki):
    assert tls_scheduler.startswith("tls://127.0.0.1:")
    with dask_client(scheduler=tls_scheduler, security=_client_security(pki), quiet=True) as c:
        assert c.submit(operator.add, 2, 3).result(timeout=30) == 5


def test_tls_run_through_the_cli(tls_scheduler, pki, meds_path, tmp_path, noisy_exponentials):
    out = tmp_path / "run"
    rc = main(_run_argv(meds_path, out, "--scheduler", tls_scheduler,
                        "--tls-ca-file", pki["cluster-ca"], "--tls-cert", pki["client-cert"],
                        "--tls-key", pki["client-key"]))
    assert rc == 0
    ids = read_catalog(str(out / "catalog")).column("id").to_numpy()
    expected = noisy_exponentials(N).ids
    np.testing.assert_array_equal(np.sort(ids), np.sort(expected))


def test_tls_from_dask_config(tls_scheduler, pki):
    """Without --tls-* options, Dask's distributed.comm.tls.* configuration is used."""
    args = build_parser().parse_args(["run", "x.fits", "--out", "o", "--scheduler",
                                      tls_scheduler])
    with dask.config.set({"distributed.comm.tls.ca-file": pki["cluster-ca"],
                          "distributed.comm.tls.client.cert": pki["client-cert"],
                          "distributed.comm.tls.client.key": pki["client-key"]}):
        with dask_client(**cluster_options(args), quiet=True) as client:
            assert client.submit(operator.mul, 3, 4).result(timeout=30) == 12


def test_tls_scheduler_refuses_clients_without_its_certificates(tls_scheduler, pki):
    # no certificates at all: said before connecting
    with pytest.raises(ClusterConfigError, match="--tls-cert"):
        with dask_client(scheduler=tls_scheduler):
            pass
    # a certificate the cluster's CA did not sign, or no TLS: the scheduler refuses
    rogue = _client_security(pki, cert="rogue")
    cases = [(tls_scheduler, rogue, "TLS handshake failed"),
             (tls_scheduler.replace("tls://", "tcp://"), None, "cannot reach")]
    for address, security, message in cases:
        start = time.monotonic()
        with pytest.raises(SchedulerUnreachableError, match=message):
            with dask_client(scheduler=address, security=security,
                             connect_timeout=SHORT_TIMEOUT):
                pass
        assert time.monotonic() - start < SHORT_TIMEOUT + 3


def test_tls_errors_are_one_line(tls_scheduler, pki, meds_path, tmp_path, capsys):
    missing = str(tmp_path / "missing.pem")
    cases = [
        ["--scheduler", tls_scheduler],
        ["--scheduler", tls_scheduler, "--tls-ca-file", pki["cluster-ca"], "--tls-cert",
         missing],
        ["--scheduler", tls_scheduler.replace("tls://", "tcp://"),
         "--tls-ca-file", pki["cluster-ca"], "--tls-cert", pki["client-cert"]],
        ["--scheduler", tls_scheduler, "--tls-ca-file", pki["client-key"], "--tls-cert",
         pki["client-cert"]],  # a key where the CA belongs
    ]
    errors = []
    for i, cluster_args in enumerate(cases):
        rc = main(_run_argv(meds_path, tmp_path / f"run{i}", *cluster_args))
        err = capsys.readouterr().err.strip().splitlines()
        assert rc == 2, cluster_args
        assert len(err) == 1 and err[0].startswith("mcalflow run: error: "), err
        errors.append(err[0])
    assert "--tls-ca-file" in errors[0]
    assert missing in errors[1]
    assert "tls://" in errors[2]
    assert pki["client-key"] in errors[3]

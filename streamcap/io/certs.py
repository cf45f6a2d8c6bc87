"""Test TLS material for Zenoh (`streamcap certs`): a certificate authority, a server certificate
for the given names/addresses and client certificates (for mutual TLS and access-control rules by
certificate common name), made with the `openssl` command line. Keys are unencrypted: for test
rigs and as a recipe; a production rig uses its own PKI.
"""

from __future__ import annotations

import ipaddress
import shutil
import subprocess
import tempfile
from pathlib import Path


class CertificateError(RuntimeError):
    """openssl is missing or failed (the message says which step)."""


def _openssl(*args: str, step: str) -> None:
    proc = subprocess.run(["openssl", *args], capture_output=True, text=True)
    if proc.returncode != 0:
        last = (proc.stderr.strip().splitlines() or ["no message"])[-1]
        raise CertificateError(f"openssl failed making the {step}: {last}")


def _san(hosts: list[str]) -> str:
    entries = []
    for h in hosts:
        try:
            ipaddress.ip_address(h)
            entries.append(f"IP:{h}")
        except ValueError:
            entries.append(f"DNS:{h}")
    return ",".join(entries)


def _signed(out: Path, name: str, common_name: str, days: int, extensions: str, ca: Path, ca_key: Path) -> None:
    key, csr, cert = out / f"{name}-key.pem", out / f"{name}.csr", out / f"{name}.pem"
    _openssl("req", "-new", "-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1", "-nodes",
             "-keyout", str(key), "-subj", f"/CN={common_name}", "-out", str(csr), step=f"{name} key")
    with tempfile.NamedTemporaryFile("w", suffix=".ext") as ext:
        ext.write(extensions)
        ext.flush()
        _openssl("x509", "-req", "-in", str(csr), "-CA", str(ca), "-CAkey", str(ca_key), "-CAcreateserial",
                 "-days", str(days), "-sha256", "-extfile", ext.name, "-out", str(cert), step=f"{name} certificate")
    csr.unlink()
    key.chmod(0o600)


def make_test_certificates(out: str | Path, hosts: list[str], clients: list[str], days: int = 365) -> dict[str, Path]:
    """Write ca.pem/ca-key.pem, server.pem/server-key.pem (valid for `hosts`) and one
    <client>.pem/<client>-key.pem per client common name into `out`. Returns name -> path."""
    if shutil.which("openssl") is None:
        raise CertificateError("the openssl command is not installed (apt-get install openssl)")
    if not hosts:
        raise CertificateError("certs: expected at least one --host name or address for the server certificate")
    for c in clients:
        if not c or not all(ch.isalnum() or ch in "-_." for ch in c) or c in ("ca", "server"):
            raise CertificateError(f"certs: client name {c!r}: expected letters, digits, - _ . (not 'ca' or 'server')")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    ca, ca_key = out / "ca.pem", out / "ca-key.pem"
    _openssl("req", "-x509", "-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1", "-nodes", "-days", str(days),
             "-keyout", str(ca_key), "-out", str(ca), "-subj", "/CN=streamcap test CA",
             "-addext", "basicConstraints=critical,CA:TRUE", "-addext", "keyUsage=critical,keyCertSign,cRLSign",
             step="certificate authority")
    ca_key.chmod(0o600)
    leaf = "basicConstraints=CA:FALSE\nkeyUsage=critical,digitalSignature,keyEncipherment\n"
    _signed(out, "server", hosts[0], days, leaf + f"extendedKeyUsage=serverAuth\nsubjectAltName={_san(hosts)}\n", ca, ca_key)
    written = {"ca": ca, "ca key": ca_key, "server": out / "server.pem", "server key": out / "server-key.pem"}
    for c in clients:
        _signed(out, c, c, days, leaf + f"extendedKeyUsage=clientAuth\nsubjectAltName=DNS:{c}\n", ca, ca_key)
        written[c] = out / f"{c}.pem"
        written[f"{c} key"] = out / f"{c}-key.pem"
    (out / "ca.srl").unlink(missing_ok=True)
    return written

import stat

import pytest
from cryptography import x509
from cryptography.hazmat.primitives import serialization
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from common import keys
from common.cli import main


def mode(path) -> int:
    return stat.S_IMODE(path.stat().st_mode)


def test_init_makes_a_ca_and_one_certificate_per_role(tmp_path):
    d = tmp_path / "keys"
    written = keys.init(d)
    assert {p.name for p in written} == {
        f"{n}.{ext}" for n in ("ca", "drone1", "groundstation", "operator", "viewer") for ext in ("pem", "key")
    }
    assert mode(d) == 0o700
    assert all(mode(p) == 0o600 for p in written if p.suffix == ".key")
    ca = x509.load_pem_x509_certificate((d / "ca.pem").read_bytes())
    for name in ("drone1", "groundstation", "operator", "viewer"):
        cert = x509.load_pem_x509_certificate((d / f"{name}.pem").read_bytes())
        cert.verify_directly_issued_by(ca)  # raises if the CA did not sign it
        assert keys.common_name(d / f"{name}.pem") == name
        key = serialization.load_pem_private_key((d / f"{name}.key").read_bytes(), password=None)
        assert key.public_key().public_numbers() == cert.public_key().public_numbers()
    assert keys.names_in(d) == ["drone1", "groundstation", "operator", "viewer"]


def test_keys_are_never_overwritten(tmp_path):
    d = tmp_path / "keys"
    keys.init(d)
    before = {p.name: p.read_bytes() for p in d.iterdir()}
    with pytest.raises(keys.KeysError, match="already holds a CA"):
        keys.init(d)
    with pytest.raises(keys.KeysError, match="never overwritten"):
        keys.add(d, "drone1")
    assert {p.name: p.read_bytes() for p in d.iterdir()} == before


def test_add_signs_with_the_same_ca_and_checks_names(tmp_path):
    d = tmp_path / "keys"
    keys.init(d)
    keys.add(d, "drone2")
    ca = x509.load_pem_x509_certificate((d / "ca.pem").read_bytes())
    x509.load_pem_x509_certificate((d / "drone2.pem").read_bytes()).verify_directly_issued_by(ca)
    assert mode(d / "drone2.key") == 0o600
    for bad in ("ca", "a/b", "", "x" * 65, "drone 3"):
        with pytest.raises(keys.KeysError):
            keys.add(d, bad)
    with pytest.raises(keys.KeysError, match="no CA"):
        keys.add(tmp_path / "elsewhere", "drone3")


def test_cli_init_add_and_refusals(tmp_path, capsys):
    d = tmp_path / "k"
    assert main(["keys", "init", str(d)]) == 0
    assert main(["keys", "add", "drone2", "--dir", str(d)]) == 0
    assert (d / "drone2.pem").is_file()
    capsys.readouterr()
    assert main(["keys", "add", "drone2", "--dir", str(d)]) == 2
    err = capsys.readouterr().err
    assert err.startswith("forkpath keys: error:") and "never overwritten" in err and len(err.splitlines()) == 1


@settings(max_examples=50, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(data=st.binary(max_size=2048))
def test_names_in_skips_files_that_are_not_certificates(tmp_path, data):
    """keys_dir is read by every node at start: garbage in a .pem file is no role, never a crash."""
    d = tmp_path / "fuzz"
    d.mkdir(exist_ok=True)
    (d / "junk.pem").write_bytes(b"-----BEGIN CERTIFICATE-----\n" + data + b"\n-----END CERTIFICATE-----\n")
    (d / "raw.pem").write_bytes(data)
    assert keys.names_in(d) == []

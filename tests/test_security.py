"""--secure key material and session config: real certificates (cryptography), the policy
Zenoh parses, and the -c/-e/-l semantics kept. No network."""

from __future__ import annotations

import argparse
import json
import stat

import pytest
import zenoh
from cryptography import x509
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

from toatrack import security, transport
from toatrack.scenario import load_scenario
from toatrack.services import check_secure, topology


def cert(path):
    return x509.load_pem_x509_certificate(path.read_bytes())


def cn_of(c) -> str:
    return c.subject.get_attributes_for_oid(NameOID.COMMON_NAME)[0].value


@pytest.fixture(scope="module")
def material(tmp_path_factory):
    d = tmp_path_factory.mktemp("sec") / "secure"
    table = topology.nodes(load_scenario("example1"), include_runner=True)
    security.write_run(d, table, "demo", router_sans=["10.1.2.3", "router.example"])
    return d, table


def test_one_certificate_per_node_signed_by_the_run_ca(material):
    d, table = material
    ca = cert(d / security.CA_CERT)
    assert ca.extensions.get_extension_for_class(x509.BasicConstraints).value.ca
    for n in table:
        c = cert(d / f"{n.common_name}.pem")
        assert cn_of(c) == n.common_name
        c.verify_directly_issued_by(ca)  # raises if not signed by this CA
        assert not c.extensions.get_extension_for_class(x509.BasicConstraints).value.ca
        eku = c.extensions.get_extension_for_class(x509.ExtendedKeyUsage).value
        assert {ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH} <= set(eku)
        assert c.not_valid_after_utc <= ca.not_valid_after_utc
    assert cn_of(cert(d / "anchor-3.pem")) == "anchor-3"


def test_another_ca_does_not_verify(material, tmp_path):
    d, _ = material
    other = security.write_material(tmp_path / "other", ["anchor-3"], label="other")
    with pytest.raises(Exception):  # noqa: B017 - InvalidSignature or ValueError
        cert(other / "anchor-3.pem").verify_directly_issued_by(cert(d / security.CA_CERT))


def test_private_keys_are_0600_and_the_directory_0700(material):
    d, table = material
    assert stat.S_IMODE(d.stat().st_mode) == 0o700
    for path in [security.ca_dir_of(d) / security.CA_KEY,
                 *(d / f"{n.common_name}.key" for n in table)]:
        assert stat.S_IMODE(path.stat().st_mode) == 0o600, path


def test_subject_alternative_names(material):
    d, _ = material

    def sans(name):
        ext = cert(d / name).extensions.get_extension_for_class(x509.SubjectAlternativeName)
        return {str(v) for v in ext.value.get_values_for_type(x509.IPAddress)} | set(
            ext.value.get_values_for_type(x509.DNSName))

    assert {"127.0.0.1", "localhost", "10.1.2.3", "router.example"} <= sans("router-0.pem")
    assert sans("anchor-3.pem") == {"127.0.0.1", "localhost"}


def test_rewriting_keeps_identities_and_adds_new_names(material):
    d, _ = material
    before = (d / "anchor-3.pem").read_bytes()
    security.write_material(d, ["anchor-3", "anchor-99"], label="demo")
    assert (d / "anchor-3.pem").read_bytes() == before  # a restart keeps its identity
    cert(d / "anchor-99.pem").verify_directly_issued_by(cert(d / security.CA_CERT))


def test_policy_and_router_config_files_parse_in_zenoh(material):
    d, table = material
    policy = json.loads((d / security.POLICY).read_text())
    assert policy == topology.access_policy(table, "demo")
    conf = zenoh.Config.from_file(str(d / security.ROUTER_CONFIG))
    assert json.loads(conf.get_json("mode")) == "router"
    assert json.loads(conf.get_json("listen/endpoints")) == ["tls/127.0.0.1:7447"]
    assert json.loads(conf.get_json("transport/link/protocols")) == ["tls"]
    assert json.loads(conf.get_json("transport/link/tls/enable_mtls")) is True
    assert json.loads(conf.get_json("access_control/enabled")) is True


def test_router_config_for_a_container_path(material):
    d, _ = material
    conf = security.router_config(security.Identity(d, "router-0"), {"enabled": False},
                                  ["tls/0.0.0.0:7447"], root="/secure")
    tls = conf["transport"]["link"]["tls"]
    assert tls["root_ca_certificate"] == "/secure/ca.pem"
    assert tls["listen_private_key"] == "/secure/router-0.key"


def test_missing_material_is_one_clear_error(tmp_path, capsys):
    with pytest.raises(security.SecurityError, match="no ca.pem .*for anchor-3"):
        security.Identity(tmp_path, "anchor-3").check()
    (tmp_path / "ca.pem").write_text("x")
    with pytest.raises(security.SecurityError, match="no anchor-3.pem"):
        security.Identity(tmp_path, "anchor-3").check()
    args = argparse.Namespace(secure=tmp_path, secure_mode="client", config=None, id="3")
    with pytest.raises(SystemExit) as exc:
        check_secure(args, "anchor", "3")
    assert exc.value.code == 2
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and "anchor-3" in err


def test_cli_writes_a_run_and_refuses_a_bad_run_id(tmp_path, capsys):
    assert security.main([str(tmp_path / "s"), "--run-id", "cli-1"]) == 0
    assert (tmp_path / "s" / "mobile-0.key").is_file()
    assert "toatrack/cli-1/" in (tmp_path / "s" / security.POLICY).read_text()
    assert security.main([str(tmp_path / "t"), "--run-id", "no spaces"]) == 2
    assert "run id" in capsys.readouterr().err


# --------------------------------------------------------------------------- config


def ident(material, cn="anchor-3"):
    return security.Identity(material[0], cn)


def test_secure_peer_becomes_a_tls_client_without_the_policy(material):
    v = transport.config_values("peer", secure=ident(material))
    assert v["mode"] == "client"
    assert v["connect/endpoints"] == [transport.DEFAULT_SECURE_ROUTER]
    assert "listen/endpoints" not in v
    assert v["transport/link/protocols"] == ["tls"]
    assert v["transport/link/tls/enable_mtls"] is True
    assert v["transport/link/tls/connect_certificate"].endswith("anchor-3.pem")
    assert "access_control" not in v  # the router enforces it


def test_secure_router_and_peer_mode_enforce_the_policy(material):
    r = transport.config_values("router", secure=ident(material, "router-0"))
    assert r["listen/endpoints"] == [transport.DEFAULT_SECURE_ROUTER]
    assert r["access_control"]["default_permission"] == "deny"
    p = transport.config_values("peer", secure=ident(material),
                                secure_mode=transport.SECURE_PEER)
    assert p["mode"] == "peer" and p["listen/endpoints"] == [transport.DEFAULT_SECURE_LISTEN]
    assert p["access_control"]["enabled"] is True


def test_insecure_values_are_unchanged():
    v = transport.config_values("peer")
    assert v["mode"] == "peer" and v["connect/endpoints"] == [transport.DEFAULT_ROUTER]
    assert not any(k.startswith("transport/link/tls") or k == "access_control" for k in v)


def test_a_config_file_keeps_what_it_sets(material, tmp_path):
    f = tmp_path / "z.json5"
    f.write_text(json.dumps({"transport": {"link": {"tls": {
        "root_ca_certificate": "/elsewhere/ca.pem"}}},
        "access_control": {"enabled": True, "default_permission": "allow"}}))
    v = transport.config_values("router", config_file=f, secure=ident(material, "router-0"))
    assert "transport/link/tls/root_ca_certificate" not in v  # the file's is kept
    assert "access_control" not in v
    assert v["transport/link/tls/listen_certificate"].endswith("router-0.pem")
    # flags still win
    v = transport.config_values("peer", ["tls/10.0.0.1:7447"], config_file=f,
                                secure=ident(material))
    assert v["connect/endpoints"] == ["tls/10.0.0.1:7447"]
    conf = transport.zenoh_config("peer", ["tls/10.0.0.1:7447"], config_file=f,
                                  secure=ident(material))
    assert json.loads(conf.get_json("transport/link/tls/root_ca_certificate")) == (
        "/elsewhere/ca.pem")
    assert json.loads(conf.get_json("mode")) == "client"


def test_the_flags_reach_every_service(material):
    import importlib

    for service in ("router", "target", "anchor", "mobile", "fusion", "navigator", "recorder"):
        mod = importlib.import_module(f"toatrack.services.{service}.__main__")
        args = mod.build_parser().parse_args(["--secure", str(material[0]),
                                              "--secure-mode", "peer"])
        assert args.secure == material[0] and args.secure_mode == "peer"

"""Key hygiene and observers of a secure run, without a network: the CA key away from the
node keys (or deleted), a day's lifetime, an observer certificate issued after the run's
material whose common name the policy already names, read-only. The real secure run
observed is tests/integration/test_observer.py."""

from __future__ import annotations

import datetime as dt
import stat

import pytest
import zenoh
from cryptography import x509
from cryptography.x509.oid import NameOID

from toatrack import messages, security
from toatrack.scenario import load_scenario
from toatrack.services import topology

RUN = "keys"


def cert(path):
    return x509.load_pem_x509_certificate(path.read_bytes())


def allowed(policy: dict, cn: str, message: str, key: str) -> bool:
    """As Zenoh decides: an ingress allow rule of a subject with this CN includes the key."""
    rules = {r["id"]: r for r in policy["rules"]}
    subjects = {s["id"] for s in policy["subjects"] if cn in s["cert_common_names"]}
    for pol in policy["policies"]:
        if not subjects & set(pol["subjects"]):
            continue
        for rid in pol["rules"]:
            r = rules[rid]
            if "ingress" in r["flows"] and message in r["messages"] and any(
                    zenoh.KeyExpr(k).includes(zenoh.KeyExpr(key)) for k in r["key_exprs"]):
                return True
    return False


@pytest.fixture
def table():
    return topology.nodes(load_scenario("example1"), include_runner=True)


def test_the_ca_key_is_kept_apart_0600_and_certificates_last_a_day(tmp_path, table):
    d = security.write_run(tmp_path / "run" / "secure", table, RUN)
    assert not (d / security.CA_KEY).exists()  # not beside the node keys
    ca_dir = tmp_path / "run" / "secure-ca"
    assert security.ca_dir_of(d) == ca_dir
    assert stat.S_IMODE(ca_dir.stat().st_mode) == 0o700
    assert stat.S_IMODE((ca_dir / security.CA_KEY).stat().st_mode) == 0o600
    c = cert(d / "anchor-3.pem")
    life = c.not_valid_after_utc - c.not_valid_before_utc
    assert dt.timedelta(hours=23) < life <= dt.timedelta(days=1, minutes=5)
    # the run's CA still issues (a restart keeps identities, a new name gets one)
    security.write_material(d, ["anchor-99"], label=RUN)
    cert(d / "anchor-99.pem").verify_directly_issued_by(cert(d / security.CA_CERT))


def test_the_ca_key_can_be_deleted_once_the_certificates_are_issued(tmp_path, table):
    d = security.write_run(tmp_path / "secure", table, RUN, keep_ca=False, days=0.5,
                           observers=["dash"])
    assert not list(tmp_path.rglob(security.CA_KEY))  # nowhere
    assert (tmp_path / "observers" / "dash" / "observer-0.pem").is_file()  # issued before
    assert cert(d / "fusion-0.pem").not_valid_after_utc - dt.datetime.now(dt.UTC) < \
        dt.timedelta(hours=12, minutes=1)
    with pytest.raises(security.SecurityError, match="deleted"):
        security.write_material(d, ["anchor-99"], label=RUN)
    with pytest.raises(security.SecurityError, match="deleted"):
        security.issue_observer(d, "late")


def test_an_observer_issued_later_is_read_only_under_the_existing_policy(tmp_path, table,
                                                                       capsys):
    run_dir = tmp_path / RUN
    d = security.write_run(run_dir / "secure", table, RUN)
    policy_before = (d / security.POLICY).read_text()
    assert security.cert_main(["observer", str(run_dir), "--name", "dash"]) == 0
    out = run_dir / "observers" / "dash"
    assert str(out) in capsys.readouterr().out
    assert (d / security.POLICY).read_text() == policy_before  # nothing to change
    c = cert(out / "observer-0.pem")
    assert c.subject.get_attributes_for_oid(NameOID.COMMON_NAME)[0].value == "observer-0"
    c.verify_directly_issued_by(cert(d / security.CA_CERT))
    assert (out / security.CA_CERT).read_bytes() == (d / security.CA_CERT).read_bytes()
    assert stat.S_IMODE((out / "observer-0.key").stat().st_mode) == 0o600
    security.Identity(out, "observer-0").check()
    policy = security.Identity(d, "router-0").load_policy()
    k = messages.Keys(RUN)
    for msg, key in [("declare_subscriber", k.estimate_all()), ("declare_subscriber",
                                                                  k.cmd_all()),
                     ("declare_liveliness_subscriber", k.health_all()),
                     ("liveliness_query", k.health_all()), ("query", k.health_all())]:
        assert allowed(policy, "observer-0", msg, key), (msg, key)
    for key in (k.estimate(), k.cmd("mobile/0"), k.toa("anchor/3", "target/0"),
                k.truth("target/0"), k.health("observer", 0)):
        assert not allowed(policy, "observer-0", "put", key), key
    for msg in ("declare_queryable", "reply", "liveliness_token", "delete"):
        assert not allowed(policy, "observer-0", msg, k.health("observer", 0)), msg
    for key in (k.toa_all(), k.truth_all(), k.all()):  # estimates, commands, health only
        assert not allowed(policy, "observer-0", "declare_subscriber", key), key
    # a second one under the same name is refused in one line
    assert security.cert_main(["observer", str(run_dir), "--name", "dash"]) == 2
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and "holds an observer" in err


def test_bad_names_and_lifetimes_are_one_line(tmp_path, capsys):
    assert security.cert_main(["observer", str(tmp_path), "--name", "no spaces"]) == 2
    assert "observer name" in capsys.readouterr().err
    assert security.cert_main(["observer", str(tmp_path)]) == 2
    assert "not a secure run directory" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        security.cert_main(["observer", str(tmp_path), "--days", "0"])


def test_launch_takes_the_key_flags():
    from toatrack.launch import build_parser

    args = build_parser().parse_args(["--cert-days", "0.25", "--ca-key", "delete",
                                      "--observer", "a", "--observer", "b"])
    assert security.key_options(args) == {"days": 0.25, "keep_ca": False,
                                          "observers": ["a", "b"]}
    default = security.key_options(build_parser().parse_args([]))
    assert default == {"days": 1.0, "keep_ca": True, "observers": []}

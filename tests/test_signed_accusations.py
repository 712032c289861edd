"""Carried accusations a liar cannot forge (issue 31): ``forge`` lies, signatures under ``--secure``.

A liar (robot 3, F = 1, the paper's ring of 5 without its [fdi] table) lies on its own block, accuses robot 4
itself and carries a made-up accusation "robot 2 accuses robot 4": with its own that is a quorum of F + 1. Where
carried accusations are not authenticated it blocklists the honest robot 4; where they are
(``[resilience] authenticated``, what ``--secure`` gives) every receiver drops the forgery and only the liar is
blocklisted. The robot processes sign and check with the identities ``formation certs`` mints
(:mod:`bus.security`).
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from e2e_helpers import paper_with, unique_ns

from bus import wire
from bus.security import AccusationSigner, AccusationVerifier, TlsIdentity, accusation_message
from bus.wire import MessageError
from experiment.scenario import ScenarioError, dumps, load, parse
from formation.deploy.certs import mint
from formation.sim.simulator import Trace, run, simulate_resilience

LIE_AT = 21.0
FORGER = {"agent": 3, "start": LIE_AT, "kind": "lie", "offset": [0.2, 0.0], "accuse": [4], "forge": [[2, 4]]}


def ring5(lies: list[dict], duration: float = 30.0, **res: object):
    return paper_with(None, duration=duration, robot_faults=lies, resilience={"mode": "blocklist", **res})


@pytest.fixture(scope="module")
def certs(tmp_path_factory: pytest.TempPathFactory) -> Path:
    d = tmp_path_factory.mktemp("certs")
    mint(d, 5)
    return d


# ---------------------------------------------------------------------- the simulator


def test_a_forging_liar_blocklists_an_honest_robot_unless_accusations_are_authenticated() -> None:
    _, blk = simulate_resilience(ring5([FORGER]))
    assert blk is not None
    lie = round(LIE_AT / 0.05)
    assert blk.acc.knowledge[0][(1, 3)] == lie  # robot 1 took "robot 2 accuses robot 4" from the liar's flood
    blocked = {e.target for e in blk.events if e.event == "blocklisted" and e.observer != 3}
    assert blocked == {4}  # the honest robot 4, and the liar goes free (robot 4's accusation no longer counts)
    _, auth = simulate_resilience(ring5([FORGER], authenticated=True))
    assert auth is not None
    honest = {e.target for e in auth.events if e.event == "blocklisted" and e.observer != 3}
    assert honest == {3}  # nobody honest; the liar still blocklisted by every honest robot
    assert {e.observer for e in auth.events if e.event == "blocklisted" and e.target == 3} >= {1, 2, 4, 5}
    assert all((1, 3) not in auth.acc.knowledge[r] for r in (0, 1, 3, 4))  # the forgery held by the liar only
    # refused by the liar's two neighbours, robot 2 (in its own name) and robot 4
    assert auth.refused == {(1, 1, 3, lie), (3, 1, 3, lie)}


def test_authentication_changes_nothing_without_a_forgery() -> None:
    lies = [{"agent": 3, "start": LIE_AT, "kind": "lie", "offset": [0.2, 0.0], "accuse": [2, 4]}]
    a, blk_a = simulate_resilience(ring5(lies))
    b, blk_b = simulate_resilience(ring5(lies, authenticated=True))
    assert blk_a is not None and blk_b is not None and blk_a.events == blk_b.events and not blk_b.refused
    assert np.array_equal(a.xhat, b.xhat)


def test_bad_forge_keys_are_one_line() -> None:
    doc = ring5([FORGER]).raw
    cases = [([[3, 4]], "'robot_faults[0].forge' names the liar itself (robot 3) as an accuser"),
             ([[2, 2]], "'robot_faults[0].forge' has robot 2 accuse itself"),
             ([[2, 9]], "'robot_faults[0].forge' names robot 9, which does not exist (robots are 1..5)"),
             ([2, 4], "'robot_faults[0].forge' must be a non-empty list of [accuser, accused] pairs"),
             ([[2, 4], [2, 4]], "'robot_faults[0].forge' names a pair twice")]
    for forge, message in cases:
        bad = {**doc, "robot_faults": [{**FORGER, "forge": forge}]}
        with pytest.raises(ScenarioError) as info:
            parse(bad, "<test>")
        assert message in str(info.value) and "\n" not in str(info.value), str(info.value)
    with pytest.raises(ScenarioError, match="'resilience.authenticated'"):
        parse({**doc, "resilience": {"mode": "blocklist", "authenticated": "yes"}}, "<test>")
    only = parse({**doc, "robot_faults": [{"agent": 3, "start": 1.0, "kind": "lie", "mode": "accuse",
                                           "forge": [[2, 4]]}]}, "<test>")
    assert only.robot_faults[0].forge == ((2, 4),) and only.robot_faults[0].accuse == ()
    assert parse(dumps_doc(only.raw), "<again>").robot_faults[0].forge == ((2, 4),)


def dumps_doc(doc: dict) -> dict:
    import tomllib
    return tomllib.loads(dumps(doc))


# ---------------------------------------------------------------------- the wire and the signatures


def test_the_res_field_carries_signatures_and_certificates_and_a_bad_one_is_named(certs: Path) -> None:
    ns = "sig-test"
    s2 = AccusationSigner(TlsIdentity(certs, "agent-2"), ns)
    s3 = AccusationSigner(TlsIdentity(certs, "agent-3"), ns)
    acc = ((2, 4, 420), (3, 4, 420))
    sig = (s2.sign(*acc[0]), s3.sign(*acc[1]))
    assert all(len(x) == wire.ACCUSATION_SIG_BYTES for x in sig)
    res = wire.EstimateRes(acc, ((4, 2.0), (0, 0.0)), sig, ((2, s2.certificate), (3, s3.certificate)))
    x = np.zeros((5, 2))
    limit = wire.estimate_max_bytes(5, 2, fdi=False, res=True, signed=True)
    payload = wire.encode_estimate(3, 421, 21.05, 0, x, res=res)
    got = wire.decode_estimate(payload, sender=3, n_agents=5, dim=2, max_bytes=limit)
    assert got.res == res
    with pytest.raises(MessageError) as info:  # a signature cut short is named
        wire.encode_estimate(3, 421, 21.05, 0, x, res=res._replace(sig=(sig[0], sig[1][:10])))
    assert str(info.value) == "shape: res.sig has 74 bytes, expected 64 per accusation (2 accusations: 128)"
    with pytest.raises(MessageError, match="res.cert names a robot outside 1..5"):
        wire.encode_estimate(3, 421, 21.05, 0, x, res=res._replace(certs=((7, s2.certificate),)))
    # the receiver's check: the accuser's certificate against the CA, then the signature over (ns, a, v, s)
    v = AccusationVerifier(certs / "ca.pem", ns)
    assert v.check(2, 4, 420, sig[0], s2.certificate) is None
    assert v.check(3, 4, 420, sig[1], s3.certificate) is None
    forged = s3.sign(2, 4, 420)  # the liar signs "robot 2 accuses robot 4" with its own key: all it can do
    assert v.check(2, 4, 420, forged, s2.certificate) == "bad signature (not robot 2's key)"
    assert v.check(2, 4, 421, sig[0], None) == "bad signature (not robot 2's key)"  # another step
    assert v.check(2, 4, 420, None, s2.certificate) == "unsigned"
    fresh = AccusationVerifier(certs / "ca.pem", ns)
    assert fresh.check(2, 4, 420, forged, s3.certificate) == "the certificate carried for robot 2 is agent-3's"
    assert fresh.check(2, 4, 420, sig[0], None) == "no certificate of robot 2 carried"
    other = AccusationVerifier(certs / "ca.pem", "another-run")  # a signature of another run is worth nothing
    assert other.check(2, 4, 420, sig[0], s2.certificate) == "bad signature (not robot 2's key)"
    assert accusation_message(ns, 2, 4, 420) != accusation_message("another-run", 2, 4, 420)


def test_a_certificate_of_another_ca_is_refused(certs: Path, tmp_path: Path) -> None:
    mint(tmp_path, 5)
    rogue = AccusationSigner(TlsIdentity(tmp_path, "agent-2"), "ns")
    v = AccusationVerifier(certs / "ca.pem", "ns")
    assert v.check(2, 4, 1, rogue.sign(2, 4, 1), rogue.certificate) == \
        "robot 2's certificate is not signed by the run's CA"


# ---------------------------------------------------------------------- the robot processes


@pytest.mark.e2e
@pytest.mark.beside
@pytest.mark.timeout(300)
def test_under_secure_a_forging_liar_blocklists_nobody_honest_and_lockstep_equals_the_simulator(
        certs: Path, tmp_path: Path) -> None:
    sc = ring5([FORGER], duration=24.0, authenticated=True)
    spec = tmp_path / "forge.toml"
    spec.write_text(dumps(sc.raw))
    out = tmp_path / "run"
    cmd = [sys.executable, "-m", "formation", "run", str(spec), "--out", str(out), "--clock", "sim",
           "--robot", "point", "--no-figures", "--no-export", "--namespace", unique_ns("sig"),
           "--secure", str(certs)]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=280, start_new_session=True)
    assert proc.returncode == 0, proc.stderr[-3000:]
    ref, blk = simulate_resilience(load(out / "replay.toml"))
    assert blk is not None
    got = Trace.load(out / "trace.npz")
    np.testing.assert_array_equal(got.x, ref.x)
    np.testing.assert_array_equal(got.xhat, ref.xhat)
    summ = json.loads((out / "summary.json").read_text())["resilience"]
    assert summ == run(load(out / "replay.toml"))[1]["resilience"]
    events = [json.loads(line) for line in (out / "resilience.jsonl").read_text().splitlines()]
    honest = {(e["robot"], e["target"]) for e in events if e["event"] == "blocklisted" and e["robot"] != 3}
    assert honest == {(1, 3), (2, 3), (4, 3), (5, 3)}  # nobody honest blocklisted by an honest robot
    # the liar's own row takes its forgery; the summary counts the honest robots' views only
    assert summ["false_blocklisted"] == [] and set(summ["blocklisted"]) == {"3"}
    logs = {i: (out / "logs" / f"agent_{i}.log").read_text() for i in range(1, 6)}
    for i in (2, 4):  # the liar's neighbours refused the forgery, once each
        line = "resilience: refused the accusation of robot 4 by robot 2 at step 420 carried by robot 3: " \
               "bad signature (not robot 2's key)"
        assert logs[i].count(line) == 1, logs[i][-2000:]
    assert all("refused" not in logs[i] for i in (1, 3, 5))


@pytest.mark.beside
@pytest.mark.timeout(300)
def test_without_secure_lockstep_takes_the_forgery_as_the_simulator_does(tmp_path: Path) -> None:
    sc = ring5([FORGER], duration=23.0)
    spec = tmp_path / "forge.toml"
    spec.write_text(dumps(sc.raw))
    out = tmp_path / "run"
    cmd = [sys.executable, "-m", "formation", "run", str(spec), "--out", str(out), "--clock", "sim",
           "--robot", "point", "--no-figures", "--no-export", "--namespace", unique_ns("fg")]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=280, start_new_session=True)
    assert proc.returncode == 0, proc.stderr[-3000:]
    ref, blk = simulate_resilience(load(out / "replay.toml"))
    assert blk is not None
    got = Trace.load(out / "trace.npz")
    np.testing.assert_array_equal(got.x, ref.x)
    np.testing.assert_array_equal(got.xhat, ref.xhat)
    summ = json.loads((out / "summary.json").read_text())["resilience"]
    assert summ == run(load(out / "replay.toml"))[1]["resilience"]
    assert "4" in summ["blocklisted"] and 4 in summ["false_blocklisted"]  # the attack works without --secure


@pytest.mark.parametrize("authenticated, secure, says", [
    (True, False, "'resilience.authenticated' is what --secure gives"),
    (False, True, "add that key so that the run and its replay agree"),
])
def test_formation_run_refuses_authenticated_and_secure_that_disagree_before_it_spawns(
        certs: Path, tmp_path: Path, authenticated: bool, secure: bool, says: str) -> None:
    spec = tmp_path / "forge.toml"
    spec.write_text(dumps(ring5([FORGER], duration=24.0, authenticated=authenticated).raw))
    out = tmp_path / "run"
    cmd = [sys.executable, "-m", "formation", "run", str(spec), "--out", str(out), "--clock", "sim",
           "--robot", "point", "--namespace", unique_ns("disagree"), *(["--secure", str(certs)] if secure else [])]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=60)
    assert proc.returncode == 1, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and says in lines[0], proc.stderr
    assert not (out / "logs").exists()  # refused before anything was spawned

"""Forged FDI announcements (docs/resilience.md, "Beside fault detection"): a liar that carries F + 1 made-up
announcements of an honest robot's exclusion in honest robots' names (``[[robot_faults]] forge_fdi``) reaches the
quorum alone where announcements are not signed; where they are (``[resilience] authenticated``, what
``--secure`` gives) every receiver drops the forgeries, nobody honest is excluded and the liar is blocklisted.

The simulator and the wire first, then the lockstep runs (``beside``): each equals ``formation sim
DIR/replay.toml`` bit for bit.
"""

from __future__ import annotations

import copy
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from e2e_helpers import read_status, rejections
from test_resil_fdi import assert_lockstep_is_the_simulator, lockstep

from bus import wire
from bus.security import AccusationSigner, AccusationVerifier, TlsIdentity
from experiment.scenario import Scenario, ScenarioError, dumps, load, parse
from formation.deploy.certs import mint
from formation.sim.simulator import Trace, run_all

LIE_AT, LIE_STEP = 21.0, 420
#: robot 3 lies by 0.2 m on its own block (so that the blocklist names it) and forges robot 1's exclusion
FORGE_FDI = {"agent": 3, "start": LIE_AT, "kind": "lie", "offset": [0.2, 0.0], "forge_fdi": 1}


def paper(duration: float, authenticated: bool | None, lies: list[dict[str, Any]] | None = None) -> Scenario:
    """The paper with ``--fdi exclude``, the blocklist (``authenticated`` None: no ``[resilience]`` at all)."""
    doc = copy.deepcopy(load("paper").raw)
    doc.update(duration=duration, robot_faults=copy.deepcopy([FORGE_FDI] if lies is None else lies))
    doc["fdi"]["action"] = "exclude"
    if authenticated is not None:
        doc["resilience"] = {"mode": "blocklist", "authenticated": authenticated}
    return parse(doc, "<test>")


def excluded_by(fdi: Any) -> set[tuple[int, int]]:
    """(observer, target) of every "excluded" event."""
    return {(e.observer, e.target) for e in fdi.events if e.event == "excluded"}


@pytest.fixture(scope="module")
def certs(tmp_path_factory: pytest.TempPathFactory) -> Path:
    d = tmp_path_factory.mktemp("certs")
    mint(d, 5)
    return d


# --------------------------------------------------------------------------- the lie key
def test_forge_fdi_is_read_checked_and_written_back() -> None:
    sc = paper(30.0, False)
    assert sc.robot_faults[0].forge_fdi == (1,)
    # F + 1 = 2 announcers, the lowest-numbered robots besides the liar and the target, at the lie's first step
    assert sc.forged_exclusions(LIE_STEP) == [(3, 2, 1), (3, 4, 1)] and sc.forged_exclusions(LIE_STEP + 1) == []
    again = parse(copy.deepcopy(sc.to_doc()), "<again>")
    assert again.robot_faults[0].forge_fdi == (1,) and "forge_fdi = [1]" in dumps(sc.to_doc())
    only = paper(30.0, None, [{"agent": 3, "start": LIE_AT, "kind": "lie", "mode": "accuse", "forge_fdi": [1, 2]}])
    assert only.robot_faults[0].accuse == () and only.forged_exclusions(LIE_STEP) == [
        (3, 2, 1), (3, 4, 1), (3, 1, 2), (3, 4, 2)]
    for bad, why in ((3, "names the liar itself"), (9, "names robot 9, which does not exist"),
                     ("1", "must be a non-empty list of robot ids"), ([1, 1], "names a robot twice")):
        with pytest.raises(ScenarioError) as info:
            paper(30.0, False, [{**FORGE_FDI, "forge_fdi": bad}])
        assert "'robot_faults[0].forge_fdi'" in str(info.value) and why in str(info.value), str(info.value)
        assert "\n" not in str(info.value)


# --------------------------------------------------------------------------- the simulator
def test_unsigned_forged_announcements_exclude_an_honest_robot_despite_the_quorum() -> None:
    _, summ, fdi, blk = run_all(paper(40.0, False))
    assert fdi is not None and blk is not None
    assert summ["fdi"]["excluded"]["1"] == LIE_STEP + fdi.params.horizon  # the attack: the forged quorum's step
    assert {o for o, t in excluded_by(fdi) if t == 1} == {1, 2, 3, 4, 5}  # every robot excludes the honest one
    assert set(summ["resilience"]["blocklisted"]) == {"3"}  # the liar is blocklisted, too late: the forgeries flooded
    assert not fdi.refused


def test_signed_announcements_drop_the_forgeries_nobody_honest_is_excluded_and_the_liar_is_blocklisted() -> None:
    trace, summ, fdi, blk = run_all(paper(40.0, True))
    assert fdi is not None and blk is not None
    honest = {(o, t) for o, t in excluded_by(fdi) if o != 3}
    assert all(t == 3 for _, t in honest)  # nobody honest excluded by an honest robot
    assert not fdi.det.excluded[[0, 1, 3, 4], 0].any()
    assert set(summ["resilience"]["blocklisted"]) == {"3"} and summ["resilience"]["false_blocklisted"] == []
    effect = LIE_STEP + fdi.params.horizon
    # refused by the liar's two neighbours (robots 2 and 4, 0-based 1 and 3), each forgery once
    assert fdi.refused == {(r, a, 0, effect) for r in (1, 3) for a in (1, 3)}
    assert all((1, 0) not in fdi.det.claims[r] and (3, 0) not in fdi.det.claims[r] for r in (0, 1, 3, 4))
    assert trace.team is not None and not trace.team[-1][2]


def test_signing_changes_nothing_without_a_forgery() -> None:
    lies = [{"agent": 3, "start": LIE_AT, "kind": "lie", "offset": [0.2, 0.0], "false_fdi": 1}]
    a, summ_a, fdi_a, _ = run_all(paper(40.0, False, lies))
    b, summ_b, fdi_b, _ = run_all(paper(40.0, True, lies))
    assert fdi_a is not None and fdi_b is not None and fdi_a.events == fdi_b.events and not fdi_b.refused
    assert np.array_equal(a.xhat, b.xhat) and summ_a["fdi"] == summ_b["fdi"]


def test_without_resilience_a_forged_announcement_is_one_more_false_announcement() -> None:
    """No quorum, no announcers: the forgery is the liar's own announcement, bit for bit ``false_fdi``'s."""
    lie = {k: v for k, v in FORGE_FDI.items() if k != "forge_fdi"}
    a, summ_a, fdi_a, _ = run_all(paper(30.0, None))
    b, summ_b, fdi_b, _ = run_all(paper(30.0, None, [{**lie, "false_fdi": 1}]))
    assert fdi_a is not None and fdi_b is not None and fdi_a.events == fdi_b.events
    assert np.array_equal(a.xhat, b.xhat) and "1" in summ_a["fdi"]["excluded"]


# --------------------------------------------------------------------------- the wire and the signatures
def test_the_exq_field_carries_signatures_and_certificates_and_a_bad_one_is_named(certs: Path) -> None:
    ns = "exq-sig"
    s2 = AccusationSigner(TlsIdentity(certs, "agent-2"), ns)
    s3 = AccusationSigner(TlsIdentity(certs, "agent-3"), ns)
    claims = ((2, 1, 480), (3, 1, 480))
    sig = (s2.sign(*claims[0], what="announcement"), s3.sign(*claims[1], what="announcement"))
    fdi = wire.EstimateFdi(np.zeros(5), (), None, claims, sig, ((2, s2.certificate), (3, s3.certificate)))
    x = np.zeros((5, 2))
    limit = wire.estimate_max_bytes(5, 2, fdi=True, res=True, signed=True)
    got = wire.decode_estimate(wire.encode_estimate(3, 421, 21.05, 0, x, fdi), sender=3, n_agents=5, dim=2,
                               max_bytes=limit)
    assert got.fdi is not None and got.fdi.claims == claims and got.fdi.sig == sig and got.fdi.certs == fdi.certs
    with pytest.raises(wire.MessageError) as info:  # a signature cut short is named
        wire.encode_estimate(3, 421, 21.05, 0, x, fdi._replace(sig=(sig[0], sig[1][:10])))
    assert str(info.value) == "shape: fdi.exs has 74 bytes, expected 64 per announcement (2 announcements: 128)"
    with pytest.raises(wire.MessageError, match="fdi.exc names a robot outside 1..5"):
        wire.encode_estimate(3, 421, 21.05, 0, x, fdi._replace(certs=((7, s2.certificate),)))
    v = AccusationVerifier(certs / "ca.pem", ns)
    assert v.check(2, 1, 480, sig[0], s2.certificate, what="announcement") is None
    forged = s3.sign(2, 1, 480, what="announcement")  # the liar signs in robot 2's name with its own key
    assert v.check(2, 1, 480, forged, None, what="announcement") == "bad signature (not robot 2's key)"
    assert v.check(2, 1, 480, None, None, what="announcement") == "unsigned"
    # another tag: an accusation's signature is no announcement's, and the other way round
    assert v.check(2, 1, 480, s2.sign(2, 1, 480), None, what="announcement") == "bad signature (not robot 2's key)"
    assert v.check(2, 1, 480, sig[0], None) == "bad signature (not robot 2's key)"


def test_the_size_limit_holds_for_every_announcement_signed_and_a_bigger_estimate_is_refused(certs: Path) -> None:
    n, ns = 5, "exq-size"
    signers = {i: AccusationSigner(TlsIdentity(certs, f"agent-{i}"), ns) for i in range(1, n + 1)}
    claims = tuple((a, v, 1000 + a) for a in range(1, n + 1) for v in range(1, n + 1) if a != v)
    fdi = wire.EstimateFdi(np.zeros(n), (), np.zeros(2), claims,
                           tuple(signers[a].sign(a, v, e, what="announcement") for a, v, e in claims),
                           tuple((i, s.certificate) for i, s in signers.items()))
    acc = tuple((a, v, 900) for a in range(1, n + 1) for v in range(1, n + 1) if a != v)
    res = wire.EstimateRes(acc, ((1, 1.0), (2, 0.5)), tuple(signers[a].sign(a, v, s) for a, v, s in acc),
                           tuple((i, s.certificate) for i, s in signers.items()))
    limit = wire.estimate_max_bytes(n, 2, fdi=True, res=True, signed=True)
    payload = wire.encode_estimate(3, 421, 21.05, 0, np.zeros((n, 2)), fdi, res)
    assert len(payload) <= limit  # the largest estimate a run sends fits
    assert wire.decode_estimate(payload, sender=3, n_agents=n, dim=2, max_bytes=limit).fdi is not None
    unsigned = wire.estimate_max_bytes(n, 2, fdi=True, res=True, signed=False)
    with pytest.raises(wire.MessageError) as info:  # a robot of an unsigned run refuses it before unpacking
        wire.decode_estimate(payload, sender=3, n_agents=n, dim=2, max_bytes=unsigned)
    assert info.value.reason == "too_large"
    # a malformed exq entry: not bin
    import msgpack
    obj = msgpack.unpackb(payload, raw=False)
    obj["fdi"]["exs"] = "not bytes"
    with pytest.raises(wire.MessageError, match="fdi: exs and exc must be bin"):
        wire.decode_estimate(msgpack.packb(obj, use_bin_type=True), sender=3, n_agents=n, dim=2, max_bytes=limit)


# --------------------------------------------------------------------------- lockstep
@pytest.mark.beside
@pytest.mark.timeout(300)
def test_without_signatures_lockstep_excludes_the_honest_robot_as_the_simulator_does(tmp_path: Path) -> None:
    out = lockstep(paper(26.0, False), tmp_path, "forge-fdi")
    summ, _, _ = assert_lockstep_is_the_simulator(out)
    assert summ["fdi"]["excluded"]["1"] == 480  # the attack works in the robot processes too


@pytest.mark.e2e
@pytest.mark.beside
@pytest.mark.timeout(300)
def test_under_secure_lockstep_drops_the_forgeries_and_equals_the_simulator(certs: Path, tmp_path: Path) -> None:
    out = lockstep(paper(26.0, True), tmp_path, "forge-fdi-sig", "--secure", str(certs))
    summ, _, _ = assert_lockstep_is_the_simulator(out)
    _, _, fdi, _ = run_all(load(out / "replay.toml"))
    assert fdi is not None and all(t == 3 for o, t in excluded_by(fdi) if o != 3)
    assert set(summ["resilience"]["blocklisted"]) == {"3"} and summ["resilience"]["false_blocklisted"] == []
    logs = {i: (out / "logs" / f"agent_{i}.log").read_text() for i in range(1, 6)}
    for i in (2, 4):  # the liar's neighbours refused each forgery once
        for a in (2, 4):
            line = (f"resilience: refused the announcement of robot 1's exclusion (effect step 480) by robot {a} "
                    f"carried by robot 3: bad signature (not robot {a}'s key)")
            assert logs[i].count(line) == 1, logs[i][-2000:]
    assert all("refused the announcement" not in logs[i] for i in (1, 3, 5))
    assert rejections(read_status(out))["announcement_refused"] == 4
    got = Trace.load(out / "trace.npz")
    assert got.team is not None and not got.team[-1][2]


@pytest.mark.e2e
@pytest.mark.beside
@pytest.mark.timeout(300)
def test_under_secure_genuine_signed_announcements_exclude_a_stuck_robot_as_the_simulator_does(
        certs: Path, tmp_path: Path) -> None:
    """Every robot isolates the stuck robot 1 and signs its announcement; every receiver checks and takes them:
    the quorum's exclusion at the simulator's step, nothing refused."""
    sc = paper(26.0, True, [])
    sc = parse({**copy.deepcopy(sc.raw), "actuator_faults": [{"agent": 1, "start": 20.5, "kind": "stuck"}]}, "<t>")
    out = lockstep(sc, tmp_path, "stuck-sig", "--secure", str(certs))
    summ, _, _ = assert_lockstep_is_the_simulator(out)
    assert summ["fdi"]["excluded"] == {"1": 509}
    assert "announcement_refused" not in rejections(read_status(out))


@pytest.mark.e2e
@pytest.mark.beside
@pytest.mark.timeout(300)
def test_under_secure_a_warm_restart_checks_its_sources_announcements_as_the_simulator_does(
        certs: Path, tmp_path: Path) -> None:
    """Robot 1 stuck, robot 4 down from 26 s to 27 s and restarted warm: it takes its source's signed
    announcements (checked) and excludes robot 1 again at its restart step, as ``formation sim`` does."""
    doc = copy.deepcopy(paper(29.0, True, []).raw)
    doc.update(actuator_faults=[{"agent": 1, "start": 20.5, "kind": "stuck"}],
               crashes=[{"agent": 4, "at": 26.0, "restart": 27.0, "warm": True}])
    out = lockstep(parse(doc, "<t>"), tmp_path, "warm-sig", "--secure", str(certs))
    ref, sim_summ, fdi, _ = run_all(load(out / "replay.toml"))
    got = Trace.load(out / "trace.npz")
    for name in ("x", "xhat", "estimation_error", "formation_error"):
        np.testing.assert_array_equal(getattr(got, name), getattr(ref, name), err_msg=name)
    assert fdi is not None and (540, 4, 1) in {(e.step, e.observer, e.target) for e in fdi.events
                                               if e.event == "excluded"}
    assert "excludes robot 1 from the team at step 540" in (out / "logs" / "agent_4.restart1.log").read_text()
    assert "announcement_refused" not in rejections(read_status(out))


def test_a_secure_run_without_authenticated_refuses_a_forging_lie_in_one_line() -> None:
    """Under --secure the robots drop forged announcements that `formation sim` takes without ``authenticated``:
    the run and its replay would differ, so `formation run` refuses, as it does for forged accusations."""
    import click

    from formation.cli.commands import _check_authenticated

    with pytest.raises(click.ClickException) as info:
        _check_authenticated(paper(30.0, False), secure=True)
    assert "robot_faults[].forge_fdi" in info.value.message and "authenticated = true" in info.value.message
    _check_authenticated(paper(30.0, True), secure=True)  # signed: the run and the simulator agree
    _check_authenticated(paper(30.0, False), secure=False)

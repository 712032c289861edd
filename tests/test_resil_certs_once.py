"""Under ``--secure`` an estimate carries each certificate once (docs/resilience.md, "Signed announcements"): an
announcer that also accuses has its certificate in the ``res`` field only, and a receiver checks the announcement
with the certificates of both fields (``agents.node.Agent._authentic_claims``)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from agents.node import _announcer_certs
from bus import wire
from bus.security import AccusationSigner, AccusationVerifier, TlsIdentity
from formation.deploy.certs import mint

NS = "certs-once"


@pytest.fixture(scope="module")
def signers(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict[int, AccusationSigner]]:
    d = tmp_path_factory.mktemp("certs")
    mint(d, 5)
    return d, {i: AccusationSigner(TlsIdentity(d, f"agent-{i}"), NS) for i in range(1, 6)}


def test_an_announcer_that_accuses_has_its_certificate_in_res_only(
        signers: tuple[Path, dict[int, AccusationSigner]]) -> None:
    certs, s = signers
    acc = ((2, 3, 430), (4, 3, 430))  # robots 2 and 4 accuse the liar 3
    claims = tuple((a, 3, 490) for a in range(1, 6) if a != 3) + ((3, 1, 480),)  # 1, 2, 4, 5 announce robot 3
    res = wire.EstimateRes(acc, ((3, 4.0), (1, 0.5)), tuple(s[a].sign(a, v, k) for a, v, k in acc),
                           tuple((a, s[a].certificate) for a in (2, 4)))
    assert _announcer_certs(claims, res) == [1, 3, 5] and _announcer_certs(claims, None) == [1, 2, 3, 4, 5]
    sigs = tuple(s[a].sign(a, v, e, what="announcement") for a, v, e in claims)
    once = wire.EstimateFdi(np.zeros(5), (), None, claims, sigs,
                            tuple((a, s[a].certificate) for a in _announcer_certs(claims, res)))
    twice = once._replace(certs=tuple((a, s[a].certificate) for a in range(1, 6)))
    x = np.zeros((5, 2))
    small, big = (wire.encode_estimate(1, 500, 25.0, 0, x, f, res) for f in (once, twice))
    saved = len(big) - len(small)
    print(f"estimate: {len(big)} B with every announcer's certificate, {len(small)} B with each once")
    assert saved >= 2 * len(s[2].certificate)  # robots 2 and 4's certificates, once each
    # a receiver that knows no certificate yet checks every announcement with both fields' certificates
    got = wire.decode_estimate(small, sender=1, n_agents=5, dim=2,
                               max_bytes=wire.estimate_max_bytes(5, 2, fdi=True, res=True, signed=True))
    assert got.fdi is not None and got.res is not None
    both = dict((*got.fdi.certs, *got.res.certs))
    fresh = AccusationVerifier(certs / "ca.pem", NS)
    assert [fresh.check(a, v, e, sig, both.get(a), what="announcement")
            for (a, v, e), sig in zip(got.fdi.claims, got.fdi.sig, strict=True)] == [None] * len(claims)
    alone = AccusationVerifier(certs / "ca.pem", NS)  # with the fdi field's alone robot 2's would not check
    assert alone.check(2, 3, 490, got.fdi.sig[1], dict(got.fdi.certs).get(2), what="announcement") is not None

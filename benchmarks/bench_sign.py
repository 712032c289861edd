"""What signed accusations cost (``--secure`` with the blocklist): a script that prints Markdown tables.

    python -m benchmarks.bench_sign            # a few seconds

1. Per accusation: signing it (:class:`bus.security.AccusationSigner`, ECDSA P-256, once by its accuser),
   checking its signature (:class:`bus.security.AccusationVerifier`, once per receiver: a pair a robot knows is
   not checked again) and checking an accuser's certificate against the CA (once per accuser per receiver):
   best of 5 repeats of 200, in microseconds.
2. What an estimate of the paper's team (N = 5, n = 2) weighs with K accusations of A accusers, unsigned and
   signed (64 bytes a signature, one certificate of about 0.5 kB per accuser), in bytes.
"""

from __future__ import annotations

import tempfile
import timeit
from pathlib import Path

import numpy as np

from benchmarks._common import machine_header
from bus import wire
from bus.security import AccusationSigner, AccusationVerifier, TlsIdentity
from formation.deploy.certs import mint


def main() -> None:
    print("\n".join(machine_header()))
    with tempfile.TemporaryDirectory() as tmp:
        d = Path(tmp)
        mint(d, 5)
        signers = {i: AccusationSigner(TlsIdentity(d, f"agent-{i}"), "bench") for i in range(1, 6)}
        s2 = signers[2]
        n = 200
        sign = min(timeit.repeat(lambda: s2.sign(2, 4, 420), number=n, repeat=5)) / n
        sig = s2.sign(2, 4, 420)
        v = AccusationVerifier(d / "ca.pem", "bench")
        assert v.check(2, 4, 420, sig, s2.certificate) is None
        verify = min(timeit.repeat(lambda: v.check(2, 4, 420, sig, s2.certificate), number=n, repeat=5)) / n

        def cert() -> None:
            AccusationVerifier(d / "ca.pem", "bench").add(2, s2.certificate)
        cert_us = min(timeit.repeat(cert, number=n // 4, repeat=5)) / (n // 4)
        print("\n## Per accusation\n")
        print("| what | once per | time [us] |")
        print("|---|---|---:|")
        print(f"| sign (ECDSA P-256, SHA-256) | accusation, at its accuser | {sign * 1e6:.1f} |")
        print(f"| check a signature | accusation, at each receiver | {verify * 1e6:.1f} |")
        print(f"| check a certificate against the CA (and load the CA) | accuser, at each receiver | "
              f"{cert_us * 1e6:.1f} |")
        print("\n## Estimate size (N = 5, n = 2)\n")
        print("| accusations K | accusers A | unsigned [B] | signed [B] | added [B] |")
        print("|---:|---:|---:|---:|---:|")
        x = np.zeros((5, 2))
        top = ((1, 1.0), (2, 0.5))
        for acc in ([], [(2, 3, 430)], [(2, 3, 430), (4, 3, 430)], [(2, 3, 430), (4, 3, 430), (3, 4, 420)],
                    [(a, v, 400) for a in range(1, 6) for v in range(1, 6) if a != v]):
            res = wire.EstimateRes(tuple(acc), top)
            plain = len(wire.encode_estimate(3, 500, 25.0, 0, x, res=res))
            accusers = sorted({a for a, _, _ in acc})
            signed = res._replace(sig=tuple(signers[a].sign(a, b, s) for a, b, s in acc),
                                  certs=tuple((a, signers[a].certificate) for a in accusers))
            size = len(wire.encode_estimate(3, 500, 25.0, 0, x, res=signed if acc else res))
            print(f"| {len(acc)} | {len(accusers)} | {plain} | {size} | {size - plain} |")


if __name__ == "__main__":
    main()

"""Which code a benchmark's or a study's figures came from, as their stamps name it: the short
commit, and where the package's or the experiments' code differs from that commit, the digest
of what runs (catsac_jax.provenance's), so that "commit abc1234" under a table is never a
commit the figures did not come from. Standard library and catsac_jax.provenance only: the
SBX worker of gym_baseline.py imports it in a venv without the package's dependencies."""

from __future__ import annotations

import hashlib
import os

from catsac_jax import provenance

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
# What the benchmarks and campaigns write: figures, not the code that made them.
RESULTS = ("results",)


def stamp(repo: str = REPO) -> str:
    """E.g. "872acfa", or "872acfa with uncommitted changes 3f9c2d10ab4e" where catsac_jax/ or
    experiments/ (its results aside) differ from the commit, "872acfa (uncommitted changes
    unknown)" where git could not compare them; "unknown" outside a checkout."""
    head = provenance.commit(os.path.join(repo, "catsac_jax"))
    if head == provenance.UNKNOWN:
        return head
    digests = (provenance.changes(os.path.join(repo, "catsac_jax")),
               provenance.changes(os.path.join(repo, "experiments"), skip=RESULTS))
    if digests == ("none", "none"):
        return head[:7]
    if provenance.UNKNOWN in digests:
        return f"{head[:7]} (uncommitted changes unknown)"
    both = hashlib.sha1(" ".join(digests).encode()).hexdigest()[:12]
    return f"{head[:7]} with uncommitted changes {both}"

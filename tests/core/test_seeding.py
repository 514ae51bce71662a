"""The one seed derivation (``seeding.derive_seed``): stable, distinct per path, 63-bit."""

from __future__ import annotations

import hashlib

import pytest
from hypothesis import given
from hypothesis import strategies as st

from parallelcbf_core.seeding import derive_seed

_PARTS = st.one_of(st.integers(min_value=0, max_value=2**62), st.text(max_size=12))


def test_the_derivation_is_the_documented_hash() -> None:
    """The exact function (a change would silently re-seed every campaign): the top 63 bits of
    SHA-256 of ``parallelcbf:<root>:<parts>``, as collection's shard seeds always were."""
    digest = hashlib.sha256(b"parallelcbf:20261214:open:0").digest()
    assert derive_seed(20261214, "open", 0) == int.from_bytes(digest[:8], "big") >> 1
    assert derive_seed(7) == int.from_bytes(hashlib.sha256(b"parallelcbf:7").digest()[:8],
                                            "big") >> 1


@given(root=st.integers(min_value=0, max_value=2**62), path=st.lists(_PARTS, max_size=4))
def test_seeds_are_63_bit_and_reproducible(root: int, path: list[int | str]) -> None:
    seed = derive_seed(root, *path)
    assert 0 <= seed < 2**63
    assert seed == derive_seed(root, *path)


def test_paths_of_a_campaign_never_share_a_seed() -> None:
    """Every stage, iteration, round and scene of a run gets its own stream."""
    seeds = [derive_seed(1, stage, "iteration", k) for stage in ("bc", "critic", "ppo")
             for k in range(200)]
    seeds += [derive_seed(1, "dagger", "round", r, s) for r in range(10)
              for s in ("open", "single", "multi", "dynamic")]
    seeds += [derive_seed(1, b, i) for b in ("open", "single") for i in range(100)]
    seeds += [derive_seed(r) for r in range(100)]
    assert len(set(seeds)) == len(seeds)


def test_bad_parts_are_refused() -> None:
    with pytest.raises(TypeError, match="root seed"):
        derive_seed(True)
    with pytest.raises(TypeError, match="str or int"):
        derive_seed(1, 2.5)  # type: ignore[arg-type]

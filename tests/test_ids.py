"""Episode ids as 64-bit numbers: their order, the grid's digest, the ids older folders hold, set work."""

import hashlib

import numpy as np

from mpcbench.bench.record import ids


def test_ids_are_held_as_numbers_and_keep_the_digest_and_order_of_their_strings():
    """Hex ids as 64-bit numbers (8 bytes, not 16), the grid digest as the sorted strings'."""
    strings = [hashlib.sha256(str(i).encode()).hexdigest()[:16] for i in range(1000)]
    held = ids.id_values(strings)
    assert held.dtype == np.uint64 and held.nbytes == 8 * len(strings)
    assert ids.id_strings(held) == strings  # in their order
    assert ids.id_strings(ids.id_set(held)) == sorted(strings)  # numbers sort as the strings do
    want = hashlib.sha256("\n".join(sorted(strings)).encode()).hexdigest()[:16]
    assert ids.digest(ids.id_set(strings)) == want  # the grid id older folders hold
    assert ids.digest(ids.id_set(strings[:3])) == hashlib.sha256("\n".join(sorted(strings[:3])).encode()) \
        .hexdigest()[:16]
    assert np.array_equal(ids.unpack({"ids": "".join(sorted(strings)), "id_width": 16}), ids.id_set(strings))
    assert np.array_equal(ids.unpack({"ids": strings}), ids.id_set(strings))  # a list, as the first versions wrote
    assert ids.unpack({"ids": "abc", "id_width": 2}) is None
    assert ids.id_values(np.array(strings, dtype="S16")).dtype == np.uint64


def test_an_id_that_is_not_16_hex_digits_is_refused_by_name():
    """mpcbench makes every id; one that is not its (a tampered batch, an edited grid.json) is no id at all."""
    import pytest

    for other in ["a", "0123456789ABCDEF", "xyz" * 6, 12]:
        with pytest.raises(ValueError, match="not an episode id"):
            ids.id_values([f"{5:016x}", other])
    assert ids.unpack({"ids": ["0123456789ABCDEF"]}) is None
    strings = [f"{k:016x}" for k in (5, 3, 9)]
    assert ids.id_strings(ids.id_set(strings + strings[:2])) == sorted(strings)  # each once
    assert len(ids.id_values([])) == 0 and ids.id_values([]).dtype == np.uint64

"""JAX's raw threefry keys computed without JAX: `seed_key(s)` is `jax.random.PRNGKey(s)` and `fold_in(k, d)` is
`jax.random.fold_in(k, d)` (x64 off, the default), as pairs of unsigned 32-bit integers. The commands that
create an archive record a run's start key before, or without, loading JAX (tests/test_config.py checks
them against jax.random)."""

from __future__ import annotations

_MASK = 0xFFFFFFFF
_ROTATIONS = ((13, 15, 26, 6), (17, 29, 16, 24))


def _rotate_left(value: int, bits: int) -> int:
    return ((value << bits) | (value >> (32 - bits))) & _MASK


def threefry2x32(key: tuple[int, int], count: tuple[int, int]) -> tuple[int, int]:
    """Threefry-2x32 with 20 rounds (Salmon et al. 2011) of one pair of words, as `jax.random` hashes them."""
    schedule = (key[0], key[1], key[0] ^ key[1] ^ 0x1BD11BDA)
    x0, x1 = (count[0] + schedule[0]) & _MASK, (count[1] + schedule[1]) & _MASK
    for block in range(5):
        for bits in _ROTATIONS[block % 2]:
            x0 = (x0 + x1) & _MASK
            x1 = _rotate_left(x1, bits) ^ x0
        x0 = (x0 + schedule[(block + 1) % 3]) & _MASK
        x1 = (x1 + schedule[(block + 2) % 3] + block + 1) & _MASK
    return x0, x1


def seed_key(seed: int) -> tuple[int, int]:
    """`jax.random.PRNGKey(seed)`: the seed's low 32 bits (x64 off)."""
    return 0, seed & _MASK


def fold_in(key: tuple[int, int], data: int) -> tuple[int, int]:
    """`jax.random.fold_in(key, data)`."""
    return threefry2x32(key, (0, data & _MASK))

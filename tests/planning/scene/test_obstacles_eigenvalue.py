"""planning/scene/obstacles.py ``largest_eigenvalue``: numpy's ``eigvalsh`` maximum to the last bit,
on the covariances the station's filters make (z apart from x and y) and on any other matrix."""

from __future__ import annotations

import numpy as np

from groundstation.planning.scene.obstacles import largest_eigenvalue, three_sigma


def _blocked(rng: np.random.Generator, scale: float) -> np.ndarray:
    m = rng.normal(size=(2, 2)) * np.sqrt(scale)
    c = np.zeros((3, 3))
    c[0:2, 0:2] = m @ m.T
    c[2, 2] = rng.random() * 2.0 * scale
    return c


def test_blocked_covariances_give_eigvalsh_bits() -> None:
    rng = np.random.default_rng(7)
    for i in range(4000):
        c = _blocked(rng, 10.0 ** rng.uniform(-9.0, 1.0))
        if i % 4 == 1:
            c[0, 1] = c[1, 0] = c[0, 1] * 1e-9                  # b negligible: the block splits
        elif i % 4 == 2:
            c[1, 1] = c[0, 0]                                   # equal diagonal: |a − d| = 0 < |2b|
        elif i % 4 == 3:
            c[0, 1] = c[1, 0] = 0.0
        assert largest_eigenvalue(c) == float(np.linalg.eigvalsh(c).max())


def test_other_matrices_give_eigvalsh_bits() -> None:
    rng = np.random.default_rng(8)
    for _ in range(300):
        m = rng.normal(size=(3, 3))
        c = m @ m.T                                             # z coupled: eigvalsh itself
        assert largest_eigenvalue(c) == float(np.linalg.eigvalsh(c).max())
    zero = np.zeros((3, 3))
    assert largest_eigenvalue(zero) == 0.0 == three_sigma(zero)
    assert three_sigma(np.diag([1e-4, 4e-4, 1e-6])) == 3.0 * 0.02

"""Matrix definiteness tests of Theorem 1, on the symmetric part, with one documented tolerance.

Theorem 1 compares symmetric matrices in the Loewner order (``M > 0`` positive definite, ``M >= 0``
semidefinite). Floating-point matrices that are exactly semidefinite in theory (e.g. ``P~ = 0``)
come out with eigenvalues of order 1e-16, so every test uses a tolerance

    tol = DEFINITENESS_RTOL * max(1, ||M||_2)

and reads ``M > 0`` as ``lambda_min(sym M) > tol`` and ``M >= 0`` as ``lambda_min(sym M) >= -tol``
(strict tests stay strict: an eigenvalue within tol of zero is *not* positive definite).
"""

from __future__ import annotations

import numpy as np

DEFINITENESS_RTOL = 1e-9


def _eig(M: np.ndarray) -> tuple[np.ndarray, float]:
    S = (M + M.T) / 2
    lam = np.linalg.eigvalsh(S)
    return lam, DEFINITENESS_RTOL * max(1.0, float(np.abs(lam).max()))


def is_pd(M: np.ndarray) -> bool:
    """``M > 0``: positive definite."""
    lam, tol = _eig(M)
    return bool(lam[0] > tol)


def is_psd(M: np.ndarray) -> bool:
    """``M >= 0``: positive semidefinite."""
    lam, tol = _eig(M)
    return bool(lam[0] >= -tol)


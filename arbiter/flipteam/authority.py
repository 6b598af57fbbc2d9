"""The authority transition, eqs. 3-4: (alpha_k, pi_H, pi_A, override exercised) -> alpha_{k+1}.

Under H (eq. 3) authority passes to autonomy only by consensual handoff, (1, 1). Under A (eq. 4)
(1, 1) hands authority to the human; (1, 0) is an override that passes it with probability p_k:
``exercised`` says whether it did (a Bernoulli(p_k) draw offline; what the operator actually did in
the live service). Authority is a boolean array ``is_H`` (True: alpha = H) so that one function
serves a batch of Monte Carlo trajectories and the live service's single vehicle.
"""

from __future__ import annotations

import numpy as np


def next_authority(is_H, pi_H, pi_A, exercised):
    """alpha_{k+1} as ``is_H`` (eqs. 3-4); all arguments broadcast (bool/0-1 arrays or scalars)."""
    if not (isinstance(is_H, np.ndarray) or isinstance(pi_H, np.ndarray) or isinstance(pi_A, np.ndarray)
            or isinstance(exercised, np.ndarray)):  # not any() of a generator: it cost more than the rest
        # One vehicle, one step (the live service): the same logic on Python scalars, without
        # numpy's per-call overhead; the tests check it against the array form.
        if is_H:
            return not (pi_H and pi_A)
        return bool(pi_H and (pi_A or exercised))
    is_H, pi_H, pi_A, exercised = (np.asarray(v, dtype=bool) for v in (is_H, pi_H, pi_A, exercised))
    handoff = pi_H & pi_A
    return np.where(is_H, ~handoff, handoff | (pi_H & ~pi_A & exercised))


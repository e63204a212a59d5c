"""Adam's update of every parameter of a network in one compiled loop (numba), for
:mod:`r3_ops.learning.models`.

torch's fused Adam kernel (``torch._fused_adam_``, one call for all tensors) took 35-48 us a step
on the single MDN's 27,000 parameters, as long as a fifth of its matrix products; this loop takes
19 (``bench/results.md``, Models). The update is torch's: L2 weight decay added to the gradient,
moments ``m = beta1 m + (1 - beta1) g`` and ``v = beta2 v + (1 - beta2) g^2``, the parameter moved
by ``step_size m / (sqrt(v) / sqrt(1 - beta2^t) + eps)`` with ``step_size = lr / (1 - beta1^t)``
(eps outside the square root), in the parameters' float type; it agrees with
``torch.optim.Adam``'s to float rounding (``tests/test_models.py``). Imported lazily by
``models`` (numba's import and compilation are paid by training only).
"""

from __future__ import annotations

import numpy as np
from numba import njit


@njit(cache=True, error_model="numpy")
def adam_step(parameters: tuple, gradients: tuple, exp_avgs: tuple, exp_avg_sqs: tuple,
              constants: np.ndarray) -> None:
    """One Adam update, in place, of the flat (1-D, contiguous) arrays ``parameters`` with
    ``gradients``, moments ``exp_avgs`` and ``exp_avg_sqs`` (tuples of matching arrays).
    ``constants`` (in the parameters' type): beta1, 1 - beta1, beta2, 1 - beta2, eps, weight
    decay, step size ``lr / (1 - beta1^t)`` and ``sqrt(1 - beta2^t)`` for step t (from 1)."""
    beta1, keep1, beta2, keep2 = constants[0], constants[1], constants[2], constants[3]
    eps, decay, step_size, bias2_sqrt = constants[4], constants[5], constants[6], constants[7]
    for t in range(len(parameters)):
        p, g, m, v = parameters[t], gradients[t], exp_avgs[t], exp_avg_sqs[t]
        for i in range(p.size):
            grad = g[i] + decay * p[i]
            m[i] = beta1 * m[i] + keep1 * grad
            v[i] = beta2 * v[i] + keep2 * grad * grad
            p[i] -= step_size * m[i] / (np.sqrt(v[i]) / bias2_sqrt + eps)

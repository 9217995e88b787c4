"""The numba kernel of brute-force matching (``features.py``), apart and imported where it runs,
so that the modules which only read the matching settings (the command line does, at every start)
do not load numba (0.12-0.14 s).
"""

from __future__ import annotations

import numba
import numpy as np


@numba.njit(cache=True)
def nearest_two(sim):  # type: ignore[no-untyped-def]
    """Per row of ``sim``: the column of its largest value, that value and the second largest;
    per column: the row of its largest value (the first where tied, as ``np.argmax``). One pass
    over the matrix: ``np.argpartition`` and ``np.argmax`` made two and took 7 of a fox pair's 12 ms."""
    n, m = sim.shape
    best_col = np.zeros(n, np.int64)
    best, second = np.full(n, -np.inf, np.float32), np.full(n, -np.inf, np.float32)
    col_best, col_row = np.full(m, -np.inf, np.float32), np.zeros(m, np.int64)
    for r in range(n):
        b, s, c = best[r], second[r], 0
        for j in range(m):
            x = sim[r, j]
            if x > b:
                b, s, c = x, b, j
            elif x > s:
                s = x
            if x > col_best[j]:
                col_best[j], col_row[j] = x, r
        best[r], second[r], best_col[r] = b, s, c
    return best_col, best, second, col_row

"""Summary figures the services report in their stats."""

from __future__ import annotations

import numpy as np


def percentiles(name: str, values, qs: tuple[int, ...] = (50, 90, 99)) -> dict[str, float | None]:
    """{name_pQ: the Q-th percentile of ``values``} for each Q in ``qs`` (None where there are none)."""
    a = np.asarray(values, dtype=np.float64).reshape(-1)
    return {f"{name}_p{q}": float(np.percentile(a, q)) if a.size else None for q in qs}

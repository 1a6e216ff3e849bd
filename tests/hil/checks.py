"""What several HIL tests judge a run by, from its logged rows."""

from __future__ import annotations

import numpy as np

from plant.state import STATE


def beyond_workspace_deg(sc, rows):  # type: ignore[no-untyped-def]
    """How far the platform went beyond its workspace box (deg, worst axis)."""
    q = np.degrees(rows.x[:, STATE.slice("q")])
    ws = sc.plant.workspace
    return max(
        max(q[:, i].max() - ws.bounds_deg(a)[1], ws.bounds_deg(a)[0] - q[:, i].min())
        for i, a in enumerate(("psi", "theta", "phi"))
    )

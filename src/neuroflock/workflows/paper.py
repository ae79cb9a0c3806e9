"""The paper's reported numbers (n = 30, 100 test runs; SPEC section 6)."""

from __future__ import annotations

#: Tables I and II: final diameter mean, SD; velocity convergence mean, SD.
FLOCKING: dict[str, dict[str, tuple[float, float, float, float]]] = {
    "basic": {
        "DNC-DNN": (22.8138, 2.0137, 0.0406, 0.0037),
        "DNC-LSTM": (23.7629, 2.8272, 0.0435, 0.0041),
        "DMPC": (21.1231, 2.5358, 0.0376, 0.0036),
        "CMPC": (22.0111, 2.6494, 0.0303, 0.0012),
    },
    "collision": {
        "DNC-DNN": (22.3521, 2.0362, 0.1501, 0.0180),
        "DNC-LSTM": (23.2676, 2.2193, 0.1638, 0.0211),
        "DMPC": (61.7392, 34.8767, 0.2499, 0.1941),
        "CMPC": (21.4441, 1.8788, 0.1449, 0.0258),
    },
}

#: Table III: (count, rate in %) for IC (collision scenario), OC (obstacles), PC (predator).
COLLISIONS: dict[str, dict[str, tuple[int, float]]] = {
    "DNC-DNN": {"ic": (0, 0.0), "oc": (311, 0.93), "pc": (1621, 4.85)},
    "DNC-LSTM": {"ic": (0, 0.0), "oc": (338, 1.01), "pc": (1737, 5.20)},
    "DMPC": {"ic": (17, 0.05), "oc": (569, 1.70), "pc": (2130, 6.38)},
}

#: Mean CPU time per control step, ms.
STEP_MS: dict[str, float] = {"CMPC": 10.0, "DMPC": 57.0, "DNC-DNN": 1.6, "DNC-LSTM": 1.8}

"""Chosen bounds shared by the Python API, the commands and the sweep spec (one place for each).

A leaf module (no softarm imports, no numpy), so the CLI's option types can use it without
loading the model.
"""

__all__ = ["TRANSIENT_S", "MAX_DURATION_S", "MAX_EXCITE_SAMPLES"]

#: start-up ramp + settling excluded from the error statistics [s]
TRANSIENT_S = 3.0
#: longest simulated run [s] (chosen: the 1 kHz run log is held in memory, ~50 MB per 100 s)
MAX_DURATION_S = 600.0
#: most samples an excitation log may have (chosen: ~2 GB of simulator arrays at 1e7)
MAX_EXCITE_SAMPLES = 2_000_000

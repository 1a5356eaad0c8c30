"""Controllers: PD + feedback linearisation (Eq. 12) and adaptive passivity (Eqs. 13–17)."""

from .adaptive_passivity import AdaptivePassivity
from .base import CompiledController, Controller, PythonController
from .multisection import MultiSectionAP, MultiSectionPDFL
from .pdfl import PDFL

__all__ = ["Controller", "CompiledController", "PythonController", "PDFL", "AdaptivePassivity",
           "MultiSectionPDFL", "MultiSectionAP", "make_controller"]


def make_controller(name: str, model=None, **options) -> Controller:
    """Build a controller by its CLI name: ``ap`` or ``pdfl``."""
    key = name.lower()
    if key in ("ap", "adaptive", "adaptive-passivity"):
        return AdaptivePassivity(model, **options)
    if key == "pdfl":
        return PDFL(model, **options)
    raise ValueError(f"unknown controller {name!r}; choose 'ap' or 'pdfl'")

"""A rig description (`softarm.twin.plant.RigModel`) read by name: its tables and fields, and the
rig a log's metadata describes.

A leaf below the experiments: `softarm.experiments.calibration` (free parameters ``table.field``),
`softarm.experiments.sweep` (``rig.KEY`` axes), `softarm.experiments.identification` and `softarm.io.animate` (the rig a
log was recorded on) all use it, so none of them needs to import another for it.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from typing import Any

from softarm.model.parameters import Arm
from .plant import PRESETS, RigModel

__all__ = ["rig_tables", "field_value", "known_names", "rig_from_metadata"]


def rig_tables(rig: RigModel) -> dict[str, object]:
    """The rig's tables other than the arm (regulator, encoder, ...), by name."""
    return {f.name: getattr(rig, f.name) for f in dataclasses.fields(rig)
            if f.name not in ("arm", "name")}


def field_value(rig: RigModel, table: str, name: str):
    """The value of field `name` of table `table` (``"arm"`` or a `rig_tables` name)."""
    obj = rig.arm if table == "arm" else rig_tables(rig)[table]
    return getattr(obj, name)


def known_names(rig: RigModel) -> list[str]:
    """Every field name of the rig: the arm's flat keys, then ``table.field`` of the others."""
    names = list(Arm.field_names())
    for t, obj in rig_tables(rig).items():
        names += [f"{t}.{f.name}" for f in dataclasses.fields(obj) if f.init]
    return names


def rig_from_metadata(meta: Mapping[str, Any]) -> RigModel | None:
    """The rig a log was recorded on, if its sidecar describes one; else None.

    Simulated logs carry the whole rig in ``meta["extra"]["rig"]`` (`RigModel.to_dict`
    layout; missing sections come from ``paper-rig``); a ``meta["rig"]`` that names a preset
    gives that preset.
    """
    extra = meta.get("extra") or {}
    d = extra.get("rig") if isinstance(extra, Mapping) else None
    if isinstance(d, Mapping) and isinstance(d.get("arm"), Mapping):
        from .actuation import Regulator as Reg
        from .sensing import Camera, Encoder, PressureSensor, VelocityFilter
        from .plant import Limits

        base = RigModel.preset("paper-rig")
        parts = {}
        for key, kind in (("regulator", Reg), ("encoder", Encoder),
                          ("pressure_sensor", PressureSensor),
                          ("velocity_filter", VelocityFilter), ("camera", Camera),
                          ("limits", Limits)):
            sect = d.get(key)
            parts[key] = (kind.from_dict({**getattr(base, key).to_dict(), **sect})
                          if isinstance(sect, Mapping) else getattr(base, key))
        arm = Arm.from_dict(dict(d["arm"]), base=base.arm, source="log metadata")
        return RigModel(arm=arm, name=str(d.get("name", "from-log")), **parts)
    name = meta.get("rig")
    if isinstance(name, str) and name in PRESETS:
        return RigModel.preset(name)
    return None

"""softarm.model._series: the shipped float64 tables equal a fresh exact derivation, bit for bit."""

import numpy as np

from softarm.model import _series, multisection_dynamics


def test_shipped_tables_equal_the_exact_derivation_bit_for_bit():
    fresh = _series.derived_tables()
    assert set(fresh) == {"DYN", "KIN", "MOM"}
    for name, table in fresh.items():
        shipped = getattr(_series, name)
        assert shipped.dtype == np.float64 and shipped.shape == table.shape, name
        # bit for bit (array_equal would let -0.0 == 0.0 pass)
        assert shipped.tobytes() == np.ascontiguousarray(table, np.float64).tobytes(), name


def test_shipped_tables_are_read_only_and_used_by_the_kernels_modules():
    for name in ("DYN", "KIN", "MOM"):
        assert not getattr(_series, name).flags.writeable
    assert multisection_dynamics._MOM is _series.MOM
    assert _series.DYN.shape == (_series.N_DYN, 14) and _series.KIN.shape == (_series.N_KIN, 8)


def test_write_tables_reproduces_the_shipped_module(tmp_path):
    """The generator writes what is shipped (so regenerating after a derivation change is the
    only way the tables change)."""
    import softarm.model._series_tables as shipped_module

    path = _series.write_tables(tmp_path / "_series_tables.py")
    with open(shipped_module.__file__, encoding="utf-8") as fh:
        assert (tmp_path / "_series_tables.py").read_text(encoding="utf-8") == fh.read()
    assert path == tmp_path / "_series_tables.py"


def test_without_a_readable_tables_module_the_tables_are_derived(monkeypatch):
    """A missing or broken tables module (a merge conflict) must not stop the generator:
    `_shipped` then derives the table, the same bits."""
    import sys

    monkeypatch.setitem(sys.modules, "softarm.model._series_tables", None)   # import fails
    for name in ("DYN", "KIN", "MOM"):
        table = _series._shipped(name)
        assert not table.flags.writeable
        assert table.tobytes() == getattr(_series, name).tobytes()

"""The paper's Table II (mean task-space L2 error [mm] of the 12 runs), from package data.

A leaf module (it imports nothing of softarm), so that the study, its report and the
calibration can all read the table without importing one another. The numbers are read from
``softarm/data/table2.csv``, the file `softarm calibrate --paper` fits.
"""

from __future__ import annotations

__all__ = ["PAPER_TABLE_II", "read_table_ii"]


def read_table_ii() -> dict:
    """The paper's Table II from the package data file ``softarm/data/table2.csv``.

    Returns
    -------
    dict
        label (e.g. ``"AP-L2-3"``) -> mean task-space error [mm], or None for a run the paper
        reports as unstable; in the paper's order.
    """
    import csv
    from importlib import resources

    text = resources.files("softarm").joinpath("data/table2.csv").read_text()
    return {row["label"]: (float(row["mean_task_mm"]) if row["mean_task_mm"].strip() else None)
            for row in csv.DictReader(text.splitlines())}


#: Table II of the paper: mean task-space L2 error [mm]; PDFL-L5-3 went unstable (None).
PAPER_TABLE_II = read_table_ii()

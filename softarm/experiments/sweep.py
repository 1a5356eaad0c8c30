"""Populations of closed-loop runs on Dask distributed: sweeps, from one laptop to a cluster.

Three layers, each usable alone:

- `Engine`: where batches run. By default an embedded ``distributed.LocalCluster`` (worker
  processes, one thread each, one per core); ``scheduler="tcp://HOST:PORT"`` sends the same
  batches to a running cluster (``dask scheduler`` plus ``dask worker``); one worker without a
  scheduler runs the batches in this process (nothing to start). A task is a *batch* of runs:
  one process-side loop over compiled closed-loop runs (`softarm.experiments.study.run_scenario`), so the
  scheduler's per-task cost (about a millisecond) is small next to the simulation. A worker
  that dies loses nothing: the scheduler reruns its unfinished batches elsewhere, and results
  are collected on the client as each batch finishes.
- `SweepSpec`: a small declarative spec (TOML) with grid and/or random axes over rig fields
  (any numeric key of the rig file), controller gains, payload, speed and controller, plus
  replicates. Bad specs raise `SweepSpecError` naming the table and key.
- `run_sweep`: expands the spec into runs, sends them to an engine, writes one tidy table (one
  row per run: run index, every varied parameter, seed, metrics, stable, why, time) as Parquet
  with a JSON sidecar (spec, versions, seeds, timings), summary statistics with bootstrap
  confidence intervals and figures. ``resume=True`` skips the runs already written.

Determinism: every run's seed is derived from (sweep seed, run index) by numpy's
`SeedSequence`, and the random axes are drawn on the client from the sweep seed; nothing
depends on which worker ran what, so the same spec gives the same table, bit for bit, on one
worker, two workers or a remote cluster (of the same software versions and CPU type).

A diverged run is a row (``stable = False``, ``why`` the check that failed, ``time_s`` when),
never an error; so is a run whose rig cannot start (``why = "cannot start: ..."``).

See ``docs/sweeps.md``.
"""

from __future__ import annotations

import dataclasses
import difflib
import hashlib
import inspect
import itertools
import json
import math
import os
import re
import shutil
import time
import uuid
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np

__all__ = ["Engine", "EngineError", "SweepSpec", "SweepSpecError", "Axis", "load_spec",
           "run_sweep", "SweepResult", "run_seed", "bootstrap_summary", "sweep_runs_per_s",
           "METRIC_COLUMNS", "run_row", "write_figures", "sweep_figures"]

#: metric columns of a sweep table, in order (mm unless the name says otherwise)
METRIC_COLUMNS = ("mean_task_mm", "std_task_mm", "rms_task_mm", "max_task_mm",
                  "mean_task_true_mm", "mean_actuator_mm", "saturated_ticks", "stable", "why",
                  "time_s")


#: a task that runs longer than this many run-seconds of simulation is split (chosen: keeps
#: a killed worker's loss and the progress bar's steps small)
_MAX_BATCH_RUN_SECONDS = 200.0


# =========================================================================== engine
class EngineError(RuntimeError):
    """The cluster cannot run the batches (workers without softarm, a failed batch)."""


def _have(module: str) -> bool:
    import importlib.util

    return importlib.util.find_spec(module) is not None


class Engine:
    """Where batches of runs are computed: a local cluster, a remote one, or this process.

    Parameters
    ----------
    scheduler : str, optional
        ``"tcp://HOST:PORT"``: connect to a running Dask scheduler (its workers need softarm
        installed, the same version). ``"local"``: always start an embedded LocalCluster.
        None (default): a LocalCluster, except that ``workers=1`` runs in this process.
        ``"process"``: run in this process.
    workers : int, optional
        Worker processes of the local cluster (default: one per core). Ignored for a remote
        scheduler.
    timeout : float
        Seconds to wait for a remote scheduler to answer.

    Use as a context manager; `map` runs a function over batches.
    """

    def __init__(self, scheduler: str | None = None, workers: int | None = None, *,
                 timeout: float = 20.0):
        self.timeout = float(timeout)
        if workers is not None and int(workers) < 1:
            raise ValueError(f"workers must be >= 1 (got {workers!r})")
        self.workers = int(workers) if workers is not None else (os.cpu_count() or 1)
        if scheduler is not None:
            scheduler = str(scheduler).strip()
            if scheduler not in ("local", "process") and not re.match(
                    r"^(tcp|tls|inproc|ucx|ws|wss)://\S+$", scheduler):
                raise ValueError(f"scheduler must be an address like tcp://HOST:PORT, 'local' "
                                 f"or 'process' (got {scheduler!r})")
        if scheduler is None:
            scheduler = "process" if self.workers == 1 else "local"
            if scheduler == "local" and not _have("distributed"):
                # the extra is not installed: still correct, one core
                warnings.warn("dask[distributed] is not installed: running in this process "
                              "(pip install 'softarm[sweep]' for a local cluster)",
                              RuntimeWarning, stacklevel=2)
                scheduler = "process"
        elif scheduler != "process" and not _have("distributed"):
            raise ImportError(f"scheduler {scheduler!r} needs dask[distributed]: "
                              "pip install 'softarm[sweep]'")
        self.scheduler = scheduler
        self._client = None
        self._cluster = None

    @property
    def kind(self) -> str:
        """``"process"``, ``"local"`` or ``"remote"``."""
        return self.scheduler if self.scheduler in ("process", "local") else "remote"

    def __enter__(self) -> "Engine":
        if self.kind == "process":
            return self
        import logging

        from distributed import Client, LocalCluster

        if self.kind == "local":
            # processes, one thread each: the runs are compiled, GIL-free numerics, and one
            # thread per process keeps one run per core
            self._cluster = LocalCluster(n_workers=self.workers, threads_per_worker=1,
                                         processes=True, dashboard_address=None,
                                         silence_logs=logging.ERROR,
                                         # no dashboard; its bare HTTP server (health
                                         # checks) on a free loopback port, not :8787
                                         scheduler_kwargs={"dashboard_address":
                                                           "127.0.0.1:0"})
            self._client = Client(self._cluster)
        else:
            try:
                self._client = Client(self.scheduler, timeout=f"{self.timeout}s")
            except (OSError, TimeoutError) as exc:
                raise ConnectionError(f"cannot reach the Dask scheduler at {self.scheduler}: "
                                      f"{exc} (is `dask scheduler` running there?)") from None
            self._check_workers()
        return self

    def _check_workers(self) -> None:
        """Every connected worker runs this softarm version (else the tables could differ)."""
        from softarm._version import __version__

        def probe():     # local: pickled by value, so it runs where softarm is missing too
            try:
                import softarm._version as v
                return v.__version__
            except Exception as exc:           # noqa: BLE001 - reported, not raised
                return f"missing ({type(exc).__name__})"

        bad = {w: v for w, v in self._client.run(probe).items() if v != __version__}
        if bad:
            self.close()
            w, v = next(iter(bad.items()))
            raise EngineError(f"{len(bad)} worker(s) of {self.scheduler} do not run softarm "
                              f"{__version__} (e.g. {w}: softarm {v}); install the same "
                              "version, with the [sweep] extra, on every worker")

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        if self._client is not None:
            self._client.close()
            self._client = None
        if self._cluster is not None:
            self._cluster.close()
            self._cluster = None

    def n_workers(self) -> int:
        """Workers currently connected (1 for this process)."""
        if self._client is None:
            return 1
        return len(self._client.nthreads())

    def map(self, func: Callable, context: Any, batches: Sequence, *,
            on_result: Callable[[int, Any], None] | None = None) -> list:
        """``[func(context, b) for b in batches]``, computed on the engine.

        Parameters
        ----------
        func : callable
            A module-level function (pickled by reference: workers import it).
        context : object
            Shared, picklable input sent with every batch (keep it small: a few kB).
        batches : sequence
            Picklable batch descriptions.
        on_result : callable, optional
            ``on_result(i, result)`` on the client as batch i finishes (any order). An
            exception it raises cancels the remaining batches and propagates.

        Returns
        -------
        list
            The results in batch order.
        """
        out: list = [None] * len(batches)
        if not batches:
            return out
        if self._client is None:
            if self.kind != "process":
                raise RuntimeError("Engine.map outside `with Engine(...)`")
            for i, b in enumerate(batches):
                out[i] = func(context, b)
                if on_result:
                    on_result(i, out[i])
            return out
        from distributed import as_completed

        token = uuid.uuid4().hex[:12]
        futures = {}
        for i, b in enumerate(batches):
            # pure=False and a unique key: a rerun (resume, a second sweep) is never served
            # from an old result held by the cluster
            f = self._client.submit(func, context, b, key=f"softarm-batch-{token}-{i}",
                                    pure=False)
            futures[f] = i
        try:
            for f in as_completed(list(futures)):
                i = futures[f]
                try:
                    out[i] = f.result()
                except ImportError as exc:
                    raise EngineError(f"a worker cannot import softarm ({exc}); install the "
                                      "same softarm, with the [sweep] extra, on every "
                                      "worker") from None
                except Exception as exc:   # noqa: BLE001 - any failure of a batch, named
                    raise EngineError(f"batch {i} failed on a worker: {type(exc).__name__}: "
                                      f"{exc}") from None
                f.release()
                if on_result:
                    on_result(i, out[i])
        finally:
            pending = [f for f in futures if not f.done()]
            if pending:
                self._client.cancel(pending)
        return out


# =========================================================================== spec
class SweepSpecError(ValueError):
    """A sweep spec that cannot be run; the message names the file, table and key."""


#: axis names outside the rig and the gains, with their meaning
_SCENARIO_KEYS = {"omega": "circle speed [rad/s]", "payload": "payload mass [kg]",
                  "loose": "loose (true) or rigid (false) payload",
                  "controller": "ap or pdfl"}
_SWEEP_KEYS = {"name", "seed", "duration", "rig", "model", "replicates", "batch_size",
               *_SCENARIO_KEYS}
_GAINS_CACHE: dict[str, dict] = {}


def _controller_gains(name: str) -> dict[str, float]:
    """Numeric keyword options of a controller's constructor with their defaults."""
    from softarm.control import AdaptivePassivity, PDFL

    key = name.lower()
    if key not in _GAINS_CACHE:
        cls = {"ap": AdaptivePassivity, "pdfl": PDFL}[key]
        sig = inspect.signature(cls.__init__)
        _GAINS_CACHE[key] = {p: v.default for p, v in sig.parameters.items()
                             if isinstance(v.default, float) and not isinstance(v.default, bool)}
    return _GAINS_CACHE[key]


@dataclass(frozen=True)
class Axis:
    """One varied quantity of a sweep.

    Attributes
    ----------
    key : str
        As written in the spec: ``omega``, ``payload``, ``loose``, ``controller``,
        ``gains.NAME`` or ``rig.KEY`` (``rig.mass``, ``rig.regulator.time_constant``,
        ``rig.stiffness`` (all entries), ``rig.stiffness[0]``).
    kind : {"grid", "random"}
    values : tuple
        Grid values (for a random axis: the drawn values, one per sample).
    factor : bool
        The values are factors on the base rig's value (rig keys only).
    draw : tuple
        Random axes: the distribution as given, e.g. ``("uniform", 0.8, 1.2)``.
    """

    key: str
    kind: str
    values: tuple
    factor: bool = False
    draw: tuple = ()

    @property
    def column(self) -> str:
        """Its column in the table (``...*`` marks a factor on the base value)."""
        return f"{self.key}*" if self.factor else self.key

    @property
    def target(self) -> tuple:
        """(``"scenario"``, name) / (``"gain"``, name) / (``"rig"``, table, field, index)."""
        if self.key in _SCENARIO_KEYS:
            return ("scenario", self.key)
        head, _, rest = self.key.partition(".")
        if head == "gains":
            return ("gain", rest)
        m = _RIG_KEY_RE.match(rest)
        return ("rig", m["table"] or "arm", m["field"],
                int(m["index"]) if m["index"] is not None else None)

    @property
    def numeric(self) -> bool:
        return self.key not in ("controller", "loose")


_RIG_KEY_RE = re.compile(r"^(?:(?P<table>[A-Za-z_]\w*)\.)?(?P<field>[A-Za-z_]\w*)"
                         r"(?:\[(?P<index>\d+)\])?$")


@dataclass(frozen=True)
class SweepSpec:
    """A parsed, validated sweep (see `load_spec` for the file format).

    Attributes
    ----------
    name : str
    seed : int
        Sweep seed: random axes and, with the run index, every run's seed (`run_seed`).
    duration : float
        Simulated seconds per run.
    rig, model : str
        Base truth rig (preset or TOML path) and the controllers' model (preset).
    fixed : dict
        ``controller, omega, payload, loose`` of runs that do not vary them.
    replicates : int
        Runs per point (each with its own seed).
    axes : tuple of Axis
        Grid axes first (in file order), then random axes.
    samples : int
        Draws of the random axes (1 if there are none).
    batch_size : int or None
        Runs per task (None: chosen by `run_sweep`).
    source : str
        Where the spec came from (for messages).
    data : dict
        The spec as given (JSON-able), for the sidecar and `--resume`'s check.
    """

    name: str
    seed: int
    duration: float
    rig: str
    model: str
    fixed: dict
    replicates: int
    axes: tuple
    samples: int
    batch_size: int | None
    source: str
    data: dict = field(compare=False)

    # ------------------------------------------------------------------ parse
    @classmethod
    def from_dict(cls, data: dict, source: str = "spec", *, base_dir: Path | None = None
                  ) -> "SweepSpec":
        """Validate a spec given as a dict (the parsed TOML); see `load_spec`."""
        from softarm.limits import MAX_DURATION_S, TRANSIENT_S
        from softarm.twin.plant import PRESETS, load_rig

        if not isinstance(data, dict):
            raise SweepSpecError(f"{source}: a spec is a TOML document with [sweep], [grid] "
                                 "and/or [random] tables")
        unknown = set(data) - {"sweep", "grid", "random"}
        if unknown:
            k = sorted(unknown)[0]
            raise SweepSpecError(f"{source}: unknown key {k!r}{_hint(k, ['sweep', 'grid', 'random'])}"
                                 "; the tables are [sweep], [grid] and [random]")
        sw = _table(data, "sweep", source)
        for k in sw:
            if k not in _SWEEP_KEYS:
                raise SweepSpecError(f"{source}: [sweep] unknown key {k!r}{_hint(k, _SWEEP_KEYS)}; "
                                     f"known: {', '.join(sorted(_SWEEP_KEYS))}")
        where = f"{source} [sweep]"
        name = sw.get("name", Path(source).stem if source != "spec" else "sweep")
        if not (isinstance(name, str) and 0 < len(name) <= 100 and name.isprintable()):
            raise SweepSpecError(f"{where} name: a short printable string (got {name!r})")
        seed = sw.get("seed", 0)
        if isinstance(seed, bool) or not isinstance(seed, int) or not 0 <= seed < 2 ** 32:
            raise SweepSpecError(f"{where} seed: an integer in [0, 2^32) (got {seed!r})")
        duration = _number(sw.get("duration", 10.0), f"{where} duration")
        if not TRANSIENT_S < duration <= MAX_DURATION_S:
            raise SweepSpecError(f"{where} duration: {duration:g} s is outside "
                                 f"({TRANSIENT_S:g}, {MAX_DURATION_S:g}] s: runs must exceed the "
                                 f"{TRANSIENT_S:g} s transient the statistics leave out")
        reps = sw.get("replicates", 1)
        if isinstance(reps, bool) or not isinstance(reps, int) or not 1 <= reps <= 100_000:
            raise SweepSpecError(f"{where} replicates: an integer in [1, 100000] (got {reps!r})")
        bs = sw.get("batch_size")
        if bs is not None and (isinstance(bs, bool) or not isinstance(bs, int) or bs < 1):
            raise SweepSpecError(f"{where} batch_size: an integer >= 1 (got {bs!r})")
        rig_name = sw.get("rig", "paper-rig")
        if not isinstance(rig_name, str):
            raise SweepSpecError(f"{where} rig: a preset name or a rig TOML path (got {rig_name!r})")
        if rig_name not in PRESETS and base_dir is not None and not Path(rig_name).is_absolute():
            rig_name = str((base_dir / rig_name)) if (base_dir / rig_name).exists() else rig_name
        try:
            base = load_rig(rig_name)
        except (OSError, ValueError) as exc:
            raise SweepSpecError(f"{where} rig: {exc}") from None
        model = sw.get("model", "nominal")
        if model not in PRESETS:
            raise SweepSpecError(f"{where} model: a rig preset whose arm the controllers use "
                                 f"({', '.join(PRESETS)}; got {model!r})")
        fixed = {"controller": "ap", "omega": 3.0, "payload": 0.0, "loose": True}
        for k in _SCENARIO_KEYS:
            if k in sw:
                fixed[k] = _scenario_value(k, sw[k], f"{where} {k}")

        grid_t = _table(data, "grid", source)
        rand_t = dict(_table(data, "random", source))
        samples = rand_t.pop("samples", None)
        if rand_t and samples is None:
            raise SweepSpecError(f"{source}: [random] samples: missing; how many draws of the "
                                 "random axes (an integer >= 1)")
        if samples is None:
            samples = 1
        if isinstance(samples, bool) or not isinstance(samples, int) or not 1 <= samples <= 10**7:
            raise SweepSpecError(f"{source}: [random] samples: an integer in [1, 10^7] "
                                 f"(got {samples!r})")
        dup = set(grid_t) & set(rand_t)
        if dup:
            raise SweepSpecError(f"{source}: {sorted(dup)[0]!r} is both a [grid] and a "
                                 "[random] axis")
        axes = []
        for key, raw in grid_t.items():
            axes.append(_grid_axis(key, raw, f"{source} [grid] {key}", base))
        rng = np.random.default_rng(np.random.SeedSequence([seed, 1]))
        for key, raw in rand_t.items():
            axes.append(_random_axis(key, raw, f"{source} [random] {key}", base, samples, rng))
        rig_axes = [a for a in axes if a.target[0] == "rig"]
        for i, a in enumerate(rig_axes):
            for b in rig_axes[:i]:
                if a.target[1:3] == b.target[1:3] and (
                        a.target[3] is None or b.target[3] is None or a.target[3] == b.target[3]):
                    raise SweepSpecError(f"{source}: {b.key!r} and {a.key!r} both set the same "
                                         "rig value; keep one")
        controllers = {fixed["controller"]}
        for a in axes:
            if a.key == "controller":
                controllers = set(a.values)
        for a in axes:
            if a.target[0] == "gain":
                for c in sorted(controllers):
                    gains = _controller_gains(c)
                    if a.target[1] not in gains:
                        kind = "[grid]" if a.kind == "grid" else "[random]"
                        raise SweepSpecError(
                            f"{source} {kind} {a.key}: {a.target[1]!r} is not a gain of "
                            f"controller {c!r}{_hint(a.target[1], gains)} (its gains: "
                            f"{', '.join(gains)}); a gains axis must apply to every controller "
                            "of the sweep")
        n = samples * reps
        for a in axes:
            if a.kind == "grid":
                n *= len(a.values)
        if n > 10_000_000:
            raise SweepSpecError(f"{source}: {n} runs is more than a sweep may have (10^7)")
        spec = cls(name=name, seed=seed, duration=float(duration), rig=rig_name, model=model,
                   fixed=fixed, replicates=reps, axes=tuple(axes), samples=samples,
                   batch_size=bs, source=source, data=json.loads(json.dumps(data)))
        # every single axis value on the base rig (the combinations are checked per run)
        spec._check_rig_values(base)
        return spec

    def _check_rig_values(self, base) -> None:
        for a in self.axes:
            if a.target[0] != "rig":
                continue
            vals = a.values if a.kind == "grid" else (min(a.values), max(a.values))
            for v in vals:
                try:
                    _apply_rig(base, [(a.target, a.factor, v)])
                except (TypeError, ValueError) as exc:
                    kind = "[grid]" if a.kind == "grid" else "[random]"
                    raise SweepSpecError(f"{self.source} {kind} {a.key}: {v!r} gives an invalid "
                                         f"rig: {exc}") from None

    # ------------------------------------------------------------------ expand
    @property
    def n_runs(self) -> int:
        n = self.samples * self.replicates
        for a in self.axes:
            if a.kind == "grid":
                n *= len(a.values)
        return n

    def runs(self):
        """The runs as a DataFrame, one row per run: ``run``, ``seed``, ``replicate``,
        ``controller, omega, payload, loose`` and one column per other axis.

        Order: grid points (the first grid axis varies slowest), then random samples, then
        replicates; the run index is the row number.
        """
        import pandas as pd

        grid = [a for a in self.axes if a.kind == "grid"]
        rand = [a for a in self.axes if a.kind == "random"]
        gidx = np.array(list(itertools.product(*[range(len(a.values)) for a in grid])),
                        dtype=np.int64).reshape(-1, len(grid))
        n_g = gidx.shape[0]
        n = n_g * self.samples * self.replicates
        g_of = np.repeat(np.arange(n_g), self.samples * self.replicates)
        s_of = np.tile(np.repeat(np.arange(self.samples), self.replicates), n_g)
        cols: dict[str, Any] = {"run": np.arange(n, dtype=np.int64)}
        cols["seed"] = np.array([run_seed(self.seed, i) for i in range(n)], dtype=np.int64)
        cols["replicate"] = np.tile(np.arange(self.replicates, dtype=np.int64), n_g * self.samples)
        if rand:
            cols["sample"] = s_of.astype(np.int64)
        for k in _SCENARIO_KEYS:
            cols[k] = [self.fixed[k]] * n
        for j, a in enumerate(grid):
            vals = np.empty(len(a.values), dtype=object)
            vals[:] = list(a.values)
            cols[a.column] = vals[gidx[g_of, j]].tolist() if n else []
        for a in rand:
            cols[a.column] = np.asarray(a.values)[s_of].tolist() if n else []
        df = pd.DataFrame(cols)
        for k in ("omega", "payload"):
            df[k] = df[k].astype(float)
        df["loose"] = df["loose"].astype(bool)
        df["controller"] = df["controller"].astype(str)
        for a in self.axes:
            if a.numeric:
                df[a.column] = df[a.column].astype(float)
        return df

    def digest(self) -> str:
        """SHA-256 of the spec as given (what `--resume` checks against the sidecar)."""
        return hashlib.sha256(json.dumps(self.data, sort_keys=True).encode()).hexdigest()


def _inputs_digest(spec: "SweepSpec") -> str:
    """SHA-256 of the loaded base rig and model (a rig file edited between an interrupted
    sweep and its resume must not go unnoticed: the spec holds only its name)."""
    from softarm.twin.plant import RigModel, load_rig

    rig = load_rig(spec.rig).to_dict()
    model = RigModel.preset(spec.model).arm.to_dict()
    blob = json.dumps({"rig": rig, "model": model}, sort_keys=True, default=str)
    return hashlib.sha256(blob.encode()).hexdigest()


def _hint(key: str, known) -> str:
    close = difflib.get_close_matches(str(key), sorted(known), n=1, cutoff=0.6)
    return f" (did you mean {close[0]!r}?)" if close else ""


def _table(data: dict, name: str, source: str) -> dict:
    t = data.get(name, {})
    if not isinstance(t, dict):
        raise SweepSpecError(f"{source}: {name} must be a table [{name}] (got {t!r})")
    return t


def _number(v, where: str) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        raise SweepSpecError(f"{where}: a finite number (got {v!r})")
    return float(v)


def _scenario_value(key: str, v, where: str):
    if key == "controller":
        if not (isinstance(v, str) and v.lower() in ("ap", "pdfl")):
            raise SweepSpecError(f"{where}: 'ap' or 'pdfl' (got {v!r})")
        return v.lower()
    if key == "loose":
        if not isinstance(v, bool):
            raise SweepSpecError(f"{where}: true or false (got {v!r})")
        return v
    x = _number(v, where)
    if key == "omega" and not 0 < x <= 50:
        raise SweepSpecError(f"{where}: {x:g} rad/s is outside (0, 50] rad/s")
    if key == "payload" and not 0 <= x <= 2:
        raise SweepSpecError(f"{where}: {x:g} kg is outside [0, 2] kg (a chosen bound, 4 times "
                             "the paper's heaviest payload)")
    return x


def _axis_key(key: str, where: str, base) -> None:
    """Check an axis name: scenario key, gains.NAME or rig.KEY of the base rig."""
    from softarm.twin.rig_description import field_value as _field_value, known_names as _known_names
    from softarm.twin.rig_description import rig_tables as _tables

    if key in _SCENARIO_KEYS:
        return
    head, dot, rest = key.partition(".")
    if head == "gains" and dot and re.match(r"^[A-Za-z_]\w*$", rest):
        return
    if head == "rig" and dot:
        m = _RIG_KEY_RE.match(rest)
        known = _known_names(base)
        if m:
            table = m["table"] or "arm"
            name = m["field"] if table == "arm" else f"{table}.{m['field']}"
            if name in known:
                value = _field_value(base, table, m["field"])
                idx = m["index"]
                if isinstance(value, tuple):
                    if idx is not None and not 0 <= int(idx) < len(value):
                        raise SweepSpecError(f"{where}: index {idx} out of range ({name} has "
                                             f"{len(value)} entries)")
                elif idx is not None:
                    raise SweepSpecError(f"{where}: {name} is a single number, not a list")
                if isinstance(value, bool) or not isinstance(value, (float, tuple)):
                    raise SweepSpecError(f"{where}: {name} is not a continuous rig value "
                                         f"({value!r}); only numeric fields can be swept")
                return
            raise SweepSpecError(f"{where}: unknown rig key {name!r}"
                                 f"{_hint(name, known)}; rig keys are flat arm keys "
                                 f"(rig.mass) or table.field (rig.regulator.time_constant); "
                                 f"tables: {', '.join(_tables(base))}")
    raise SweepSpecError(f"{where}: unknown axis {key!r}{_hint(key, [*_SCENARIO_KEYS, 'gains.', 'rig.'])}; "
                         "axes are omega, payload, loose, controller, gains.NAME (a controller "
                         "gain) or rig.KEY (a rig-file key, e.g. rig.mass, "
                         "rig.regulator.time_constant, rig.stiffness[0])")


def _grid_axis(key: str, raw, where: str, base) -> Axis:
    _axis_key(key, where, base)
    factor = False
    if isinstance(raw, dict):
        if set(raw) == {"factor"}:
            if not key.startswith("rig."):
                raise SweepSpecError(f"{where}: factor = [...] applies to rig keys only")
            factor, raw = True, raw["factor"]
    if isinstance(raw, dict):
        extra = set(raw) - {"start", "stop", "num"}
        if extra or set(raw) != {"start", "stop", "num"}:
            bad = sorted(extra)[0] if extra else sorted({"start", "stop", "num"} - set(raw))[0]
            raise SweepSpecError(f"{where}: {'unknown' if extra else 'missing'} key {bad!r}; a "
                                 "grid axis is a list of values, {start, stop, num} (evenly "
                                 "spaced, ends included) or, for rig keys, {factor = ...}")
        lo, hi = _number(raw["start"], f"{where} start"), _number(raw["stop"], f"{where} stop")
        num = raw["num"]
        if isinstance(num, bool) or not isinstance(num, int) or num < 1:
            raise SweepSpecError(f"{where} num: an integer >= 1 (got {num!r}); an empty axis "
                                 "has no runs")
        if num > 1 and not lo < hi:
            raise SweepSpecError(f"{where}: bad range: start ({lo:g}) must be below stop "
                                 f"({hi:g})")
        values = tuple(float(v) for v in np.linspace(lo, hi, num))
    elif isinstance(raw, list):
        if not raw:
            raise SweepSpecError(f"{where}: empty axis (no values); give at least one value")
        values = tuple(raw)
    else:
        values = (raw,)
    if len(set(map(repr, values))) != len(values):
        raise SweepSpecError(f"{where}: a value is listed twice ({list(values)})")
    if key in _SCENARIO_KEYS:
        norm = [_scenario_value(key, v, where) for v in values]
        if len(set(map(repr, norm))) != len(norm):
            raise SweepSpecError(f"{where}: a value is listed twice ({list(values)} is "
                                 f"{norm})")
    out = []
    for v in values:
        if key in _SCENARIO_KEYS:
            out.append(_scenario_value(key, v, where))
        else:
            x = _number(v, where)
            if factor and not x > 0:
                raise SweepSpecError(f"{where}: bad range: factors must be > 0 (got {x:g})")
            out.append(x)
    return Axis(key, "grid", tuple(out), factor)


_DRAWS = ("uniform", "loguniform", "factor", "choice")


def _random_axis(key: str, raw, where: str, base, n: int, rng) -> Axis:
    _axis_key(key, where, base)
    if not (isinstance(raw, dict) and len(raw) == 1):
        raise SweepSpecError(f"{where}: a random axis is one of {{uniform = [lo, hi]}}, "
                             "{loguniform = [lo, hi]}, {factor = [lo, hi]} (rig keys: uniform "
                             f"factor on the base value) or {{choice = [...]}} (got {raw!r})")
    (how, arg), = raw.items()
    if how not in _DRAWS:
        raise SweepSpecError(f"{where}: unknown distribution {how!r}{_hint(how, _DRAWS)}; "
                             f"known: {', '.join(_DRAWS)}")
    if how == "choice":
        if not isinstance(arg, list) or not arg:
            raise SweepSpecError(f"{where} choice: empty axis; a non-empty list of values")
        vals = [(_scenario_value(key, v, where) if key in _SCENARIO_KEYS else _number(v, where))
                for v in arg]
        pick = rng.integers(0, len(vals), n)
        return Axis(key, "random", tuple(vals[i] for i in pick), draw=("choice", *vals))
    if key in ("controller", "loose"):
        raise SweepSpecError(f"{where}: {key} takes choice = [...] only")
    if how == "factor" and not key.startswith("rig."):
        raise SweepSpecError(f"{where}: factor = [lo, hi] applies to rig keys only")
    if not isinstance(arg, list) or len(arg) != 2:
        raise SweepSpecError(f"{where} {how}: two numbers [lo, hi] (got {arg!r})")
    lo, hi = _number(arg[0], f"{where} {how}"), _number(arg[1], f"{where} {how}")
    if not lo < hi:
        raise SweepSpecError(f"{where} {how}: bad range: lo ({lo:g}) must be below hi ({hi:g})")
    if how in ("loguniform", "factor") and not lo > 0:
        raise SweepSpecError(f"{where} {how}: bad range: lo must be > 0 (got {lo:g})")
    if key in _SCENARIO_KEYS:
        _scenario_value(key, lo, where)
        _scenario_value(key, hi, where)
    if how == "loguniform":
        vals = np.exp(rng.uniform(math.log(lo), math.log(hi), n))
    else:
        vals = rng.uniform(lo, hi, n)
    return Axis(key, "random", tuple(float(v) for v in vals), factor=how == "factor",
                draw=(how, lo, hi))


def load_spec(path: str | Path) -> SweepSpec:
    """Read and validate a sweep spec (TOML).

    Format::

        [sweep]                 # all optional
        name = "payload-speed"
        seed = 0                # sweep seed (random axes, per-run seeds)
        duration = 10.0         # simulated s per run
        rig = "paper-rig"       # truth rig: preset or rig TOML (relative to the spec)
        model = "nominal"       # controllers' model (preset)
        controller = "ap"       # fixed values of the runs that do not vary them
        omega = 3.0
        payload = 0.5
        loose = true
        replicates = 1          # runs per point, each with its own seed
        batch_size = 8          # runs per task (default: chosen)

        [grid]                  # full factorial over these
        omega = [1.0, 2.0, 3.0]
        payload = {start = 0.0, stop = 0.5, num = 3}
        "rig.stiffness" = {factor = [0.8, 1.0, 1.2]}
        controller = ["ap", "pdfl"]

        [random]                # `samples` draws, crossed with the grid
        samples = 50
        "rig.mass" = {uniform = [1.1, 1.3]}
        "gains.Lambda" = {loguniform = [4.0, 16.0]}
        "rig.regulator.time_constant" = {factor = [0.8, 1.2]}

    Raises
    ------
    SweepSpecError
        Naming the file, table and key: unreadable file, TOML syntax, unknown key, bad range,
        empty axis, a value the rig refuses.
    """
    from softarm.model.parameters import parse_toml

    p = Path(path)
    if not p.is_file():
        raise SweepSpecError(f"{p}: no such file")
    try:
        data = parse_toml(p.read_bytes(), str(p))
    except (OSError, ValueError) as exc:
        raise SweepSpecError(str(exc)) from None
    return SweepSpec.from_dict(data, str(p), base_dir=p.parent)


def run_seed(sweep_seed: int, run: int) -> int:
    """The seed of run `run` of a sweep: a 32-bit word of ``SeedSequence([sweep_seed, run])``.

    Depends on nothing else (not the worker, not the batch), so tables are reproducible.
    """
    return int(np.random.SeedSequence([int(sweep_seed), int(run)]).generate_state(1)[0])


# =========================================================================== runs (workers)
def _apply_rig(base, changes):
    """The base rig with ``[(("rig", table, field, index), factor, value), ...]`` applied."""
    from softarm.twin.rig_description import field_value as _field_value

    per_table: dict[str, dict] = {}
    for (_, table, fname, index), factor, v in changes:
        cur = per_table.setdefault(table, {})
        value = cur.get(fname, _field_value(base, table, fname))
        orig = _field_value(base, table, fname)
        if isinstance(value, tuple):
            out = list(value)
            for i in (range(len(out)) if index is None else [index]):
                out[i] = orig[i] * v if factor else float(v)
            cur[fname] = tuple(out)
        else:
            cur[fname] = orig * v if factor else float(v)
    parts = {}
    for table, ch in per_table.items():
        parts[table] = (base.arm.replace(**ch) if table == "arm"
                        else dataclasses.replace(getattr(base, table), **ch))
    return base.replace(**parts) if parts else base


def _failed_row(why: str, t: float) -> dict:
    nan = float("nan")
    return {"mean_task_mm": nan, "std_task_mm": nan, "rms_task_mm": nan, "max_task_mm": nan,
            "mean_task_true_mm": nan, "mean_actuator_mm": nan, "saturated_ticks": 0,
            "stable": False, "why": why, "time_s": float(t)}


def run_row(rig, model, controller: str, omega: float, payload: float, loose: bool,
            gains: dict, duration: float, seed: int) -> dict:
    """Simulate one run and return its metric columns (`METRIC_COLUMNS`).

    A diverged run gives ``stable=False``, ``why`` (the check that failed) and ``time_s``
    (when) [s]; a run that cannot start (no rest position, ...) gives ``why="cannot start:
    ..."`` and ``time_s = 0``. Statistics are NaN where no stable sample is left.
    """
    from softarm.twin.simulation import STATUS
    from .study import Scenario, run_scenario

    sc = Scenario(controller, float(omega), float(payload), loose=bool(loose),
                  options=dict(gains))
    try:
        r = run_scenario(sc, rig, model, duration, int(seed))
    except ValueError as exc:
        return _failed_row(f"cannot start: {exc}", 0.0)
    with warnings.catch_warnings():
        # a run that diverged inside the transient has NaN statistics: a verdict, not a fault
        warnings.simplefilter("ignore", RuntimeWarning)
        m = r.metrics()
    if r.stable:
        why, t = "", float("nan")
    else:
        why = STATUS[r.status]
        dt = r.meta.get("dt", 0.0)
        t = float(r.t[-1] + (0.0 if r.status == 4 else dt)) if r.t.size else 0.0
    return {"mean_task_mm": m["mean_task_mm"], "std_task_mm": m["std_task_mm"],
            "rms_task_mm": m["rms_task_mm"], "max_task_mm": m["max_task_mm"],
            "mean_task_true_mm": m["mean_task_true_mm"],
            "mean_actuator_mm": m["mean_actuator_mm"],
            "saturated_ticks": int(m["saturated_ticks"]), "stable": bool(r.stable),
            "why": why, "time_s": t}


def _sweep_batch(ctx: dict, items: list) -> list[dict]:
    """Run one batch of a sweep (on a worker): items are ``(run, seed, values)``; values in
    the order of ``ctx["targets"]``. Returns ``{"run": ..., **metrics}`` per item."""
    base, model, duration = ctx["base"], ctx["model"], ctx["duration"]
    targets = ctx["targets"]
    out = []
    for run, seed, values in items:
        sc = dict(ctx["fixed"])
        gains, rig_changes = {}, []
        for (target, factor), v in zip(targets, values):
            if target[0] == "scenario":
                sc[target[1]] = v
            elif target[0] == "gain":
                gains[target[1]] = float(v)
            else:
                rig_changes.append((target, factor, v))
        try:
            rig = _apply_rig(base, rig_changes)
        except (TypeError, ValueError) as exc:
            row = _failed_row(f"invalid rig: {exc}", 0.0)
        else:
            try:
                row = run_row(rig, model, sc["controller"], sc["omega"], sc["payload"],
                              sc["loose"], gains, duration, seed)
            except (TypeError, ValueError) as exc:     # gains the controller refuses
                row = _failed_row(f"cannot start: {exc}", 0.0)
        out.append({"run": int(run), **row})
    return out


# =========================================================================== sweep driver
@dataclass
class SweepResult:
    """A finished sweep: the table, its spec and where it was written.

    Attributes
    ----------
    table : DataFrame
        One row per run, ordered by ``run`` (see `run_sweep`).
    spec : SweepSpec
    out : Path or None
    sidecar : dict
        What ``sweep.json`` holds.
    """

    table: Any
    spec: SweepSpec
    out: Path | None
    sidecar: dict

    def summary(self, n_resamples: int = 1000):
        """`bootstrap_summary` by controller (overall) and by each axis."""
        return bootstrap_summary(self.table, self.spec, seed=self.spec.seed,
                                 n_resamples=n_resamples)

    def to_pandas(self):
        """The table: one row per run (a copy)."""
        return self.table.copy()

    def plot(self):
        """Error and stability against the first swept axis (a matplotlib Figure; all the
        figures: `sweep_figures`)."""
        figs = sweep_figures(self)
        if not figs:
            raise ValueError("this sweep has no axis other than the controller to plot against")
        return figs[0][1]

    def save(self, directory) -> Path:
        """Write the sweep's files (as `run_sweep` with `out`) into directory; returns it."""
        d = Path(directory)
        d.mkdir(parents=True, exist_ok=True)
        _write_outputs(self, d)
        return d


def _batch_size(spec: SweepSpec, n: int, workers: int) -> int:
    if spec.batch_size:
        return spec.batch_size
    # at least ~8 tasks per worker (balance, small loss when a worker dies), at most
    # _MAX_BATCH_RUN_SECONDS of simulated time per task, at most 64 runs
    by_balance = max(1, math.ceil(n / (8 * max(1, workers))))
    by_time = max(1, int(_MAX_BATCH_RUN_SECONDS // spec.duration))
    return max(1, min(64, by_balance, by_time))


def _versions() -> dict:
    import platform

    import numba
    import pandas
    import scipy

    from softarm._version import __version__
    out = {"softarm": __version__, "python": platform.python_version(),
           "numpy": np.__version__, "scipy": scipy.__version__, "numba": numba.__version__,
           "pandas": pandas.__version__}
    for mod in ("dask", "distributed", "pyarrow"):
        try:
            out[mod] = __import__(mod).__version__
        except ImportError:
            out[mod] = None
    return out


def _read_done(out: Path):
    """Rows already written (runs.parquet and parts/*.parquet), or None."""
    import pandas as pd

    frames = []
    if (out / "runs.parquet").is_file():
        frames.append(pd.read_parquet(out / "runs.parquet"))
    parts = sorted((out / "parts").glob("*.parquet")) if (out / "parts").is_dir() else []
    for p in parts:
        try:
            frames.append(pd.read_parquet(p))
        except Exception:            # a part cut short by a crash: its runs are redone
            p.unlink()
    if not frames:
        return None
    df = pd.concat(frames, ignore_index=True)
    return df.drop_duplicates("run").sort_values("run", kind="stable").reset_index(drop=True)


def _write_parquet(df, path: Path) -> None:
    tmp = path.with_name(path.name + ".tmp")
    try:
        df.to_parquet(tmp, index=False)
        os.replace(tmp, path)       # atomic: a part is complete or absent
    finally:
        tmp.unlink(missing_ok=True)


def _write_json(obj, path: Path) -> None:
    """sweep.json atomically (a crash leaves the old file or the new one, never half)."""
    tmp = path.with_name(path.name + ".tmp")
    try:
        tmp.write_text(json.dumps(obj, indent=2, default=str))
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


def run_sweep(spec: SweepSpec | str | Path, out: str | Path | None = None, *,
              scheduler: str | None = None, workers: int | None = None, resume: bool = False,
              progress: Callable[[int, int], None] | None = None, figures: bool = True,
              engine: Engine | None = None) -> SweepResult:
    """Run a sweep on a Dask engine and write its outputs.

    Parameters
    ----------
    spec : SweepSpec or path
        The sweep (`load_spec` for a path).
    out : path, optional
        Output folder: ``runs.parquet`` (the table), ``sweep.json`` (spec, versions, seeds,
        timings), ``summary.csv`` (bootstrap CIs by controller), ``summary-by-axis.csv``,
        ``error-vs-AXIS.png`` per axis and ``map-A-B.png`` for the first two numeric axes.
        While running, finished batches are kept in ``parts/`` (what `resume` reads).
        None: nothing written.
    scheduler, workers : see `Engine`.
    resume : bool
        Keep the runs already in `out` (same spec, checked) and run only the others. The
        final table is the same as an uninterrupted sweep's.
    progress : callable, optional
        ``progress(runs_done, runs_total)``; an exception it raises stops the sweep (the
        finished batches stay in ``parts/``).
    figures : bool
        Write the figures.
    engine : Engine, optional
        An engine already started (reused; `scheduler` and `workers` are then ignored).

    Returns
    -------
    SweepResult

    Table columns: ``run, seed, replicate, [sample,] controller, omega, payload, loose``, one
    per further axis (``rig.KEY*`` for factors on the base value), then `METRIC_COLUMNS`:
    errors [mm] after the transient, ``saturated_ticks``, ``stable``, ``why`` (empty when
    stable) and ``time_s`` (time of divergence [s], NaN when stable).
    """
    import pandas as pd

    from softarm.twin.plant import RigModel, load_rig

    if not isinstance(spec, SweepSpec):
        spec = load_spec(spec)
    if out is not None and not _have("pyarrow"):
        raise ImportError("a sweep's table is written as Parquet, which needs pyarrow: "
                          "pip install 'softarm[sweep]'")
    t0 = time.perf_counter()
    runs = spec.runs()
    n = len(runs)
    out = Path(out) if out is not None else None
    done = None
    sidecar_path = out / "sweep.json" if out is not None else None
    if out is not None:
        if out.exists() and not out.is_dir():
            raise FileExistsError(f"{out} exists and is not a folder")
        if sidecar_path.is_file():
            if not resume:
                raise FileExistsError(f"{out} already holds a sweep ({sidecar_path.name}); "
                                      "resume it (--resume) or choose another --out")
            try:
                old = json.loads(sidecar_path.read_text(encoding="utf-8"))
            except (OSError, ValueError) as exc:
                raise ValueError(f"cannot resume {out}: {sidecar_path.name} is unreadable "
                                 f"({exc}); its finished parts are in {out / 'parts'}") from None
            if old.get("spec_sha256") != spec.digest():
                raise ValueError(f"cannot resume {out}: it holds a different sweep (its spec "
                                 f"{old.get('spec_source', '?')} differs from {spec.source}); "
                                 "choose another --out")
            for what, now in (("rig and model", _inputs_digest(spec)),
                              ("softarm version", _versions().get("softarm"))):
                key = "inputs_sha256" if what == "rig and model" else None
                was = old.get(key) if key else old.get("versions", {}).get("softarm")
                if was is not None and was != now:
                    raise ValueError(f"cannot resume {out}: the {what} changed since it "
                                     f"started ({was} -> {now}); the table would mix both; "
                                     "choose another --out")
            done = _read_done(out)
        elif out.exists() and any(out.iterdir()):
            raise FileExistsError(f"{out} exists, is not empty and holds no sweep; choose a new "
                                  "or empty folder")
        out.mkdir(parents=True, exist_ok=True)
        (out / "parts").mkdir(exist_ok=True)
    n_done = 0 if done is None else len(done)
    sidecar = {"kind": "softarm sweep", "name": spec.name, "spec": spec.data,
               "spec_source": spec.source, "spec_sha256": spec.digest(),
               "inputs_sha256": _inputs_digest(spec) if out is not None else None,
               "seeds": {"sweep_seed": spec.seed,
                         "run_seed": "SeedSequence([sweep_seed, run]).generate_state(1)[0]; "
                                     "column seed",
                         "random_axes": "default_rng(SeedSequence([sweep_seed, 1]))"},
               "runs": n, "versions": _versions(), "status": "running"}
    if out is not None:
        from softarm.io.outputs import MARKER
        (out / MARKER).write_text("softarm sweep\n")
        _write_json(sidecar, sidecar_path)

    base = load_rig(spec.rig)
    model = RigModel.preset(spec.model).arm
    varied = [a for a in spec.axes]
    ctx = {"base": base, "model": model, "duration": spec.duration, "fixed": spec.fixed,
           "targets": [(a.target, a.factor) for a in varied]}
    todo = runs if done is None else runs[~runs["run"].isin(done["run"])]
    vals = list(zip(*[todo[a.column].tolist() for a in varied])) if varied else \
        [()] * len(todo)
    items = list(zip(todo["run"].tolist(), todo["seed"].tolist(), vals))
    param_cols = list(runs.columns)
    by_run = runs.set_index("run", drop=False)
    own = engine is None
    engine = engine if engine is not None else Engine(scheduler, workers)
    new_frames = []
    counter = {"done": n_done}
    if progress:
        progress(n_done, n)
    if not items and own:
        engine = Engine("process")       # nothing left to run: no cluster to start
    try:
        if own:
            engine.__enter__()
        bs = _batch_size(spec, len(items), engine.n_workers())
        batches = [items[i:i + bs] for i in range(0, len(items), bs)]

        def on_result(i, rows):
            met = pd.DataFrame(rows)
            part = by_run.loc[met["run"].to_numpy(), param_cols].reset_index(drop=True)
            part = pd.concat([part, met.drop(columns="run")], axis=1)
            part = _typed(part)
            if out is not None:
                _write_parquet(part, out / "parts" / f"runs-{int(met['run'].iloc[0]):08d}.parquet")
            new_frames.append(part)
            counter["done"] += len(rows)
            if progress:
                progress(counter["done"], n)

        engine.map(_sweep_batch, ctx, batches, on_result=on_result)
        n_workers = engine.n_workers()
        kind = engine.kind
    finally:
        if own:
            engine.close()
    frames = ([done] if done is not None else []) + new_frames
    table = (pd.concat(frames, ignore_index=True) if frames else
             _typed(pd.DataFrame(columns=param_cols + list(METRIC_COLUMNS))))
    table = _typed(table.sort_values("run", kind="stable").reset_index(drop=True))
    wall = time.perf_counter() - t0
    sidecar.update(status="complete", wall_s=wall, resumed_runs=n_done,
                   engine={"kind": kind, "workers": n_workers,
                           "scheduler": engine.scheduler if kind == "remote" else kind},
                   batch_size=bs, stable_runs=int(table["stable"].sum()))
    result = SweepResult(table=table, spec=spec, out=out, sidecar=sidecar)
    if out is not None:
        # the whole table on disk before its parts are removed (a crash loses nothing)
        _write_parquet(table, out / "runs.parquet")
        shutil.rmtree(out / "parts")     # parts and any temp file a killed write left
        _write_outputs(result, out, figures)
    return result


def _write_outputs(result: SweepResult, out: Path, figures: bool = True) -> None:
    """runs.parquet, summary.csv, summary-by-axis.csv, the figures and sweep.json in out."""
    _write_parquet(result.table, out / "runs.parquet")
    summ = result.summary()
    summ["overall"].to_csv(out / "summary.csv", index=False)
    summ["by_axis"].to_csv(out / "summary-by-axis.csv", index=False)
    if figures:
        result.sidecar["figures"] = [p.name for p in write_figures(result, out, summ["by_axis"])]
    _write_json(result.sidecar, out / "sweep.json")


def _typed(df):
    """Fixed column dtypes, so that every part (and a resumed table) has the same schema."""
    df = df.copy()
    for c in ("run", "seed", "replicate", "sample", "saturated_ticks"):
        if c in df:
            df[c] = df[c].astype("int64")
    for c in ("stable", "loose"):
        if c in df:
            df[c] = df[c].astype(bool)
    for c in ("why", "controller"):
        if c in df:
            df[c] = df[c].astype(str)
    for c in ("mean_task_mm", "std_task_mm", "rms_task_mm", "max_task_mm", "mean_task_true_mm",
              "mean_actuator_mm", "time_s", "omega", "payload"):
        if c in df:
            df[c] = df[c].astype("float64")
    return df


# =========================================================================== statistics
def _levels(series, max_levels: int = 10):
    """Group labels for an axis column: its values, or quantile bins when there are many."""
    import pandas as pd

    if series.nunique() <= max_levels or not np.issubdtype(series.dtype, np.number):
        return series, False
    return pd.qcut(series, max_levels, duplicates="drop"), True


def _boot_ci(x: np.ndarray, stat, rng, n_resamples: int, confidence: float):
    from scipy.stats import bootstrap

    if x.size < 2 or np.all(x == x[0]):
        v = float(stat(x)) if x.size else float("nan")
        return (v, v) if x.size >= 2 else (float("nan"), float("nan"))
    r = bootstrap((x,), stat, n_resamples=n_resamples, confidence_level=confidence,
                  method="percentile", vectorized=True, random_state=rng)
    return float(r.confidence_interval.low), float(r.confidence_interval.high)


def _group_stats(g, rng, n_resamples, confidence) -> dict:
    st = g["stable"].to_numpy(dtype=float)
    err = g.loc[g["stable"], "mean_task_mm"].to_numpy(dtype=float)
    err = err[np.isfinite(err)]
    med = lambda a, axis=-1: np.median(a, axis=axis)          # noqa: E731
    mean = lambda a, axis=-1: np.mean(a, axis=axis)           # noqa: E731
    out = {"runs": int(len(g)), "stable_runs": int(st.sum()),
           "stable_fraction": float(st.mean()) if st.size else float("nan")}
    out["stable_fraction_lo"], out["stable_fraction_hi"] = _boot_ci(st, mean, rng, n_resamples,
                                                                    confidence)
    out["median_task_mm"] = float(np.median(err)) if err.size else float("nan")
    out["median_task_mm_lo"], out["median_task_mm_hi"] = _boot_ci(err, med, rng, n_resamples,
                                                                  confidence)
    out["mean_task_mm"] = float(err.mean()) if err.size else float("nan")
    out["mean_task_mm_lo"], out["mean_task_mm_hi"] = _boot_ci(err, mean, rng, n_resamples,
                                                              confidence)
    return out


def bootstrap_summary(table, spec: SweepSpec | None = None, *, seed: int = 0,
                      n_resamples: int = 1000, confidence: float = 0.95) -> dict:
    """Stability and error statistics with percentile-bootstrap confidence intervals.

    Errors (``median_task_mm``, ``mean_task_mm``) are over the stable runs only (an unstable
    run's error up to its divergence is not a tracking error); ``stable_fraction`` is over all
    runs. ``*_lo``/``*_hi`` bound the `confidence` interval (scipy.stats.bootstrap,
    percentile method, seeded); NaN with fewer than 2 values.

    Returns
    -------
    dict
        ``"overall"``: one row per controller; ``"by_axis"``: one row per (axis, level,
        controller), numeric axes with more than 10 distinct values in quantile bins
        (``level`` is the bin, ``level_mid`` its median value).
    """
    import pandas as pd

    rng = np.random.default_rng(np.random.SeedSequence([int(seed), 2]))
    rows = []
    for ctrl, g in table.groupby("controller", sort=True):
        rows.append({"controller": ctrl, **_group_stats(g, rng, n_resamples, confidence)})
    overall = pd.DataFrame(rows)
    axes = [a.column for a in spec.axes if a.key != "controller"] if spec is not None else []
    rows = []
    for col in axes:
        lev, binned = _levels(table[col])
        for (level, ctrl), g in table.groupby([lev, table["controller"]], sort=True,
                                              observed=True):
            rows.append({"axis": col, "level": str(level),
                         "level_mid": float(g[col].median()) if binned or
                         np.issubdtype(table[col].dtype, np.number) else float("nan"),
                         "controller": ctrl, **_group_stats(g, rng, n_resamples, confidence)})
    by_axis = pd.DataFrame(rows, columns=["axis", "level", "level_mid", "controller", "runs",
                                          "stable_runs", "stable_fraction",
                                          "stable_fraction_lo", "stable_fraction_hi",
                                          "median_task_mm", "median_task_mm_lo",
                                          "median_task_mm_hi", "mean_task_mm",
                                          "mean_task_mm_lo", "mean_task_mm_hi"])
    return {"overall": overall, "by_axis": by_axis}


# =========================================================================== figures
_COLORS = {"ap": "tab:red", "pdfl": "tab:blue"}


def _safe(name: str) -> str:
    return re.sub(r"[^A-Za-z0-9_.-]+", "_", name).strip("_")


def write_figures(result: SweepResult, out: Path, by_axis=None) -> list[Path]:
    """Error and stability against each axis (``error-vs-AXIS.png``), and a 2-D map of the
    first two numeric axes (``map-A-B.png``: median error and stable fraction per cell).

    `by_axis` is `bootstrap_summary`'s ``"by_axis"`` table (computed if not given)."""
    written = []
    for name, fig in sweep_figures(result, by_axis):
        path = Path(out) / name
        fig.savefig(path, dpi=100)
        written.append(path)
    return written


def sweep_figures(result: SweepResult, by_axis=None) -> list:
    """The figures of `write_figures` as (file name, matplotlib Figure) pairs."""
    from matplotlib.figure import Figure

    spec, table = result.spec, result.table
    if by_axis is None:
        by_axis = result.summary()["by_axis"]
    written = []
    for a in spec.axes:
        if a.key == "controller":
            continue
        sub = by_axis[by_axis.axis == a.column]
        fig = Figure(figsize=(9, 3.8), layout="constrained")
        ax1, ax2 = fig.subplots(1, 2)
        for ctrl, g in sub.groupby("controller"):
            x = g["level_mid"].to_numpy() if a.numeric else np.arange(len(g))
            c = _COLORS.get(ctrl, "tab:green")
            y, lo, hi = (g[k].to_numpy() for k in ("median_task_mm", "median_task_mm_lo",
                                                  "median_task_mm_hi"))
            ax1.errorbar(x, y, yerr=[np.nan_to_num(y - lo), np.nan_to_num(hi - y)], marker="o",
                         capsize=3, color=c, label=ctrl.upper())
            s, slo, shi = (g[k].to_numpy() for k in ("stable_fraction", "stable_fraction_lo",
                                                    "stable_fraction_hi"))
            ax2.errorbar(x, s, yerr=[np.nan_to_num(s - slo), np.nan_to_num(shi - s)],
                         marker="o", capsize=3, color=c, label=ctrl.upper())
            if not a.numeric:
                for axx in (ax1, ax2):
                    axx.set_xticks(x, g["level"].tolist())
        label = _axis_label(a)
        ax1.set_xlabel(label)
        ax2.set_xlabel(label)
        ax1.set_ylabel("median mean task error, stable runs [mm]")
        ax2.set_ylabel("stable fraction")
        ax2.set_ylim(-0.05, 1.05)
        for axx in (ax1, ax2):
            axx.grid(alpha=0.3)
            axx.legend(fontsize=8)
        fig.suptitle(f"{spec.name}: {len(table)} runs; bars: 95 % bootstrap CI", fontsize=9)
        written.append((f"error-vs-{_safe(a.column)}.png", fig))
    num = [a for a in spec.axes if a.numeric]
    if len(num) >= 2:
        a, b = num[0], num[1]
        la, _ = _levels(table[a.column], 8)
        lb, _ = _levels(table[b.column], 8)
        ok = table.assign(err=table["mean_task_mm"].where(table["stable"]), _a=la, _b=lb)
        ctrls = sorted(ok["controller"].unique())
        fig = Figure(figsize=(10, 0.6 + 3.6 * len(ctrls)), layout="constrained")
        axs = np.atleast_2d(fig.subplots(len(ctrls), 2))
        for row, ctrl in zip(axs, ctrls):
            g = ok[ok.controller == ctrl].groupby(["_a", "_b"], observed=False)
            err, stab = g["err"].median().unstack(), g["stable"].mean().unstack()
            for axx, data, title, cmap in (
                    (row[0], err, "median error, stable runs [mm]", "viridis"),
                    (row[1], stab, "stable fraction", "RdYlGn")):
                im = axx.imshow(data.to_numpy(dtype=float).T, origin="lower", aspect="auto",
                                cmap=cmap,
                                **({"vmin": 0, "vmax": 1} if cmap == "RdYlGn" else {}))
                axx.set_xticks(range(len(data.index)), [_short(v) for v in data.index],
                               rotation=45, fontsize=7)
                axx.set_yticks(range(len(data.columns)), [_short(v) for v in data.columns],
                               fontsize=7)
                axx.set_xlabel(_axis_label(a))
                axx.set_ylabel(_axis_label(b))
                axx.set_title(f"{ctrl.upper()}: {title}", fontsize=9)
                fig.colorbar(im, ax=axx)
        fig.suptitle(f"{spec.name}: {a.column} x {b.column} (blank: no stable run)",
                     fontsize=9)
        written.append((f"map-{_safe(a.column)}-{_safe(b.column)}.png", fig))
    return written


_UNITS = {"omega": "rad/s", "payload": "kg"}


def _axis_label(a: Axis) -> str:
    if a.factor:
        return f"{a.key} (factor on the base value)"
    unit = _UNITS.get(a.key)
    return f"{a.key} [{unit}]" if unit else a.key


def _short(v) -> str:
    if hasattr(v, "mid"):
        return f"{v.mid:.3g}"
    return f"{v:.3g}" if isinstance(v, float) else str(v)


# =========================================================================== benchmark
def _process_cpu() -> float:
    return time.process_time()


def sweep_runs_per_s(runs: int | None = None, duration: float = 10.0, *,
                     workers: int | None = None, scheduler: str | None = None,
                     quick: bool = False) -> dict:
    """Throughput of the engine against one core, for ``softarm bench``.

    Runs `runs` closed-loop runs of `duration` s (AP, loose 0.5 kg payload, 3 rad/s, each its
    own seed) on the engine (cluster start-up and a warm-up batch per worker excluded), and
    the same kind of run in this process one after another.

    On a shared machine the wall-clock ratio depends on what else runs, so the CPU time is
    measured too: of the workers (every thread: runs, communication, heartbeats) and of this
    process (client and, for a local cluster, the scheduler). ``sweep_cpu_efficiency`` = CPU
    per run in this process / CPU per run on the engine (1 = no overhead); on an idle machine
    the engine's throughput is about ``workers * sweep_cpu_efficiency`` times one core's.

    Returns
    -------
    dict
        ``sweep_runs_per_s`` (runs per wall second on the engine), ``closed_loop_runs_per_s``
        (one core, this process, median of repeats), ``sweep_speedup`` (their ratio),
        ``sweep_workers``, ``sweep_cpu_s_per_run`` (workers + this process),
        ``sweep_client_cpu_s_per_run`` (this process alone), ``closed_loop_cpu_s_per_run`` and
        ``sweep_cpu_efficiency``.
    """
    from softarm.twin.plant import RigModel, load_rig
    from .study import Scenario, run_scenario

    if quick:
        duration = min(duration, 4.0)
    base = load_rig("paper-rig")
    model = RigModel.preset("nominal").arm
    sc = Scenario("ap", 3.0, 0.5, loose=True)
    run_scenario(sc, base, model, 0.5, 0)
    walls, cpus = [], []
    for i in range(3 if quick else 5):
        t0, c0 = time.perf_counter(), time.process_time()
        run_scenario(sc, base, model, duration, i).metrics()
        walls.append(time.perf_counter() - t0)
        cpus.append(time.process_time() - c0)
    single = 1.0 / float(np.median(walls))
    single_cpu = float(np.median(cpus))
    with Engine(scheduler, workers) as eng:
        w = eng.n_workers()
        n = runs if runs is not None else max(4 * w, 8 if quick else 40)
        ctx = {"base": base, "model": model, "duration": duration,
               "fixed": {"controller": "ap", "omega": 3.0, "payload": 0.5, "loose": True},
               "targets": []}
        # warm-up: one short batch per worker (imports, numba cache)
        eng.map(_sweep_batch, {**ctx, "duration": 0.5}, [[(i, i, ())] for i in range(w)])
        items = [(i, run_seed(0, i), ()) for i in range(n)]
        bs = max(1, math.ceil(n / (4 * w)))

        def worker_cpu() -> float:
            if eng._client is None:
                return 0.0
            return float(sum(eng._client.run(_process_cpu).values()))

        wc0, c0 = worker_cpu(), time.process_time()
        t0 = time.perf_counter()
        eng.map(_sweep_batch, ctx, [items[i:i + bs] for i in range(0, n, bs)])
        wall = time.perf_counter() - t0
        client_cpu = time.process_time() - c0
        cpu = client_cpu + worker_cpu() - wc0
    rate = n / wall
    return {"sweep_runs_per_s": rate, "closed_loop_runs_per_s": single,
            "sweep_speedup": rate / single, "sweep_workers": w,
            "sweep_cpu_s_per_run": cpu / n, "closed_loop_cpu_s_per_run": single_cpu,
            "sweep_cpu_efficiency": single_cpu / (cpu / n),
            "sweep_client_cpu_s_per_run": client_cpu / n}

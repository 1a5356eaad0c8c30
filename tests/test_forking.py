"""softarm._forking: the garbage collector's start-up hold (the softarm program only)."""

import gc
import json
import os
import subprocess
import sys

import pytest

from softarm import _forking


@pytest.fixture
def collector_state():
    """Leave the collector on or off as the test found it. Objects the test froze are thawed
    with every other frozen one (gc.unfreeze has no finer grain): harmless, the collector
    then only walks them again."""
    was = gc.isenabled()
    frozen = gc.get_freeze_count()
    yield
    _forking._HELD = False
    if gc.get_freeze_count() > frozen:
        gc.unfreeze()
    (gc.enable if was else gc.disable)()


def test_hold_then_release_freezes_and_turns_the_collector_back_on(collector_state):
    gc.enable()
    _forking.hold_collector()
    assert not gc.isenabled()
    objects = [[i] for i in range(1000)]          # made during the hold
    _forking.release_collector()
    assert gc.isenabled()
    assert gc.get_freeze_count() >= len(objects)
    _forking.release_collector()                  # a second release changes nothing
    assert gc.isenabled()


def test_release_without_a_hold_is_a_no_op(collector_state):
    """Library use: a process that never held the collector is never frozen, and a user's own
    gc.disable() stays."""
    gc.disable()
    frozen = gc.get_freeze_count()
    _forking.release_collector()
    assert not gc.isenabled()
    assert gc.get_freeze_count() == frozen
    gc.enable()
    _forking.release_collector()
    assert gc.isenabled()
    assert gc.get_freeze_count() == frozen


def test_hold_keeps_a_users_disabled_collector_disabled(collector_state):
    gc.disable()
    _forking.hold_collector()
    _forking.release_collector()
    assert not gc.isenabled()


def test_release_without_freezing(collector_state):
    gc.enable()
    frozen = gc.get_freeze_count()
    _forking.hold_collector()
    _forking.release_collector(freeze=False)
    assert gc.isenabled() and gc.get_freeze_count() == frozen


def test_run_leaves_the_collector_on_when_click_stops_before_the_command(collector_state):
    """`softarm --version` / `--help` stop before the group's callback: `run` turns the
    collector on again (nothing frozen) for a caller that goes on."""
    import softarm.cli

    gc.enable()
    frozen = gc.get_freeze_count()
    for argv in (["softarm", "--version"], ["softarm", "--help"]):
        old = sys.argv
        sys.argv = argv
        try:
            with pytest.raises(SystemExit):
                softarm.cli.run()
        finally:
            sys.argv = old
        assert gc.isenabled() and gc.get_freeze_count() == frozen


def _run_program(code, tmp_path, env=None):
    """Run `code` in a fresh Python that imports this softarm; its last line of output, JSON."""
    root = os.path.dirname(os.path.dirname(os.path.abspath(_forking.__file__)))
    env = {**os.environ, **(env or {}),
           "PYTHONPATH": root + (os.pathsep + os.environ["PYTHONPATH"]
                                 if os.environ.get("PYTHONPATH") else "")}
    out = subprocess.run([sys.executable, "-P", "-c", code], capture_output=True, text=True,
                         env=env, cwd=tmp_path, timeout=600)
    assert out.returncode == 0, out.stderr[-3000:]
    return json.loads(out.stdout.strip().splitlines()[-1])


def _program(args) -> str:
    """Code that runs the softarm program (softarm.cli.run) with `args`, then prints the
    collector's state."""
    return ("import gc, json, os, sys\n"
            f"sys.argv = ['softarm'] + {list(args)!r}\n"
            "from softarm.cli import run\n"
            "try:\n"
            "    run()\n"
            "except SystemExit as e:\n"
            "    assert not e.code, e.code\n"
            "print(json.dumps({'enabled': gc.isenabled(), 'frozen': gc.get_freeze_count(),\n"
            "                  'pid': os.getpid()}))\n")


def test_a_command_runs_with_the_collector_on(tmp_path):
    """Every command but those that release the hold themselves: released by the group."""
    state = _run_program(_program(["bench", "--only", "host", "--json"]), tmp_path)
    assert state["enabled"] and state["frozen"] > 0


def _spy(tmp_path, name: str, function: str) -> str:
    """Code that wraps ``softarm.experiments.study.<function>`` to write, before it runs,
    whether the collector is on to ``tmp_path/<name>`` (``%d``: the process id)."""
    # a function of the program's top level: the worker pool pickles `_group_job` by name
    return ("import json, os, gc\n"
            "import softarm.experiments.study as study\n"
            f"_real{function} = study.{function}\n"
            f"def _spy{function}(*a):\n"
            f"    path = os.path.join({str(tmp_path)!r}, {name!r})\n"
            f"    with open(path.replace('%d', str(os.getpid())), 'w') as fh:\n"
            f"        fh.write(json.dumps(gc.isenabled()))\n"
            f"    return _real{function}(*a)\n"
            f"study.{function} = _spy{function}\n")


@pytest.mark.skipif(len(os.sched_getaffinity(0)) < 2, reason="paper forks workers on 2+ cores")
def test_paper_releases_the_hold_before_its_workers_fork(tmp_path):
    """`softarm paper` holds the collector through its start-up and releases it before the
    workers fork: the workers collect, and so does the program after the study."""
    from softarm.cli._main import _RELEASE_THEMSELVES

    assert "paper" in _RELEASE_THEMSELVES
    spies = _spy(tmp_path, "gc-%d", "_group_job") + _spy(tmp_path, "preload", "_preload")
    state = _run_program(spies + _program(["paper", "--duration", "4", "--out", "out"]),
                         tmp_path)
    assert state["enabled"] and state["frozen"] > 0
    workers = {int(p.name[3:]): json.loads(p.read_text()) for p in tmp_path.glob("gc-*")}
    assert workers and all(workers.values())
    assert state["pid"] not in workers                  # the groups ran in forked workers
    assert json.loads((tmp_path / "preload").read_text()) is False   # held during start-up
    assert (tmp_path / "out" / "report.html").is_file()


def test_paper_on_an_empty_numba_cache_compiles_with_the_collector_on(tmp_path):
    """A first-ever run compiles (cyclic garbage): the hold ends before, and nothing of the
    compile is frozen for good."""
    state = _run_program(_spy(tmp_path, "preload", "_preload")
                         + _program(["paper", "--duration", "4", "--out", "out"]), tmp_path,
                         env={"NUMBA_CACHE_DIR": str(tmp_path / "numba-cache")})
    assert json.loads((tmp_path / "preload").read_text()) is True
    assert state["enabled"]

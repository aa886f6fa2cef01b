"""flightstack.accel.compile_progress: what the CLI prints while numba compiles."""

from __future__ import annotations

import io
import re
import sys

import pytest

from flightstack import accel

pytestmark = pytest.mark.skipif(not accel.available(), reason="numba not installed")

SOURCE = '''
def inner(x):
    return 2.0 * x


def outer(x):
    return inner(x) + 1.0


def unused(x):
    return x
'''


def _module(tmp_path, monkeypatch, prefix: str, cache: str) -> str:
    """Write SOURCE as a fresh importable module with its own numba cache; its name."""
    name = f"{prefix}_{tmp_path.name.replace('-', '_')}"
    (tmp_path / f"{name}.py").write_text(SOURCE)
    monkeypatch.syspath_prepend(str(tmp_path))
    monkeypatch.setenv("FLIGHTSTACK_CACHE_DIR", str(tmp_path / cache))
    return name


def test_compilations_are_reported_and_cache_loads_are_not(tmp_path, monkeypatch):
    """GIVEN a module of 3 functions and an empty numba cache WHEN outer (calling inner) first
    runs inside compile_progress THEN a header, `compiling kernels: 1/3 outer`, `2/3 inner` and
    a summary of 2 of 3 are printed; WHEN fresh dispatchers load the same functions from the
    disk cache THEN nothing is printed."""
    name = _module(tmp_path, monkeypatch, "cp_mod", "cache")
    funcs = accel.compile_modules([name])
    out = io.StringIO()
    with accel.compile_progress(funcs, stream=out):
        assert funcs["outer"](1.5) == 4.0
    lines = out.getvalue().splitlines()
    assert lines[0].startswith("numba is compiling the kernels")
    assert re.fullmatch(r"  compiling kernels: 1/3 outer \(\d+ s\)", lines[1]), lines[1]
    assert re.fullmatch(r"  compiling kernels: 2/3 inner \(\d+ s\)", lines[2]), lines[2]
    assert lines[3].startswith("  compiled 2 of 3 kernel functions in ")
    assert len(lines) == 4

    sys.modules.pop(name)
    again = accel.compile_modules([name])
    out = io.StringIO()
    with accel.compile_progress(again, stream=out):
        assert again["outer"](1.5) == 4.0
    assert out.getvalue() == ""


def test_every_kernel_set_is_reported_when_no_set_is_named(tmp_path, monkeypatch):
    """GIVEN two kernel sets compiled apart (as the firmware's and the simulator's are) WHEN
    compile_progress() names no set and functions of both compile inside THEN both are
    reported (a set made inside the block too) and the total counts the distinct names."""
    name = _module(tmp_path, monkeypatch, "cp_all", "cache_a")
    first = accel.compile_modules([name])
    out = io.StringIO()
    with accel.compile_progress(stream=out) as prog:
        assert first["inner"](1.0) == 2.0
        monkeypatch.setenv("FLIGHTSTACK_CACHE_DIR", str(tmp_path / "cache_b"))
        sys.modules.pop(name)
        second = accel.compile_modules([name])   # a second set, made inside the block
        assert second["outer"](1.0) == 3.0
    text = out.getvalue()
    assert "compiling kernels: 1/" in text and " inner (" in text
    assert " outer (" in text, text
    assert prog.total >= 3
    assert f"compiled 2 of {prog.total} kernel functions" in text


def test_run_progress_off_a_terminal_is_one_line_per_interval(monkeypatch):
    """GIVEN run's progress printer on a stream that is not a terminal (a log, CI) WHEN the
    same line comes again and a new one comes within PROGRESS_EVERY_S THEN neither is printed
    (no run of repeated lines, no carriage returns); WHEN the interval has passed THEN the new
    line is, on a line of its own; the end prints the last line once."""
    from flightstack import run as run_mod

    clock = [100.0]
    monkeypatch.setattr(run_mod.time, "monotonic", lambda: clock[0])
    out = io.StringIO()
    shown = run_mod._ProgressOut(out)
    shown.show("t = 1")
    shown.show("t = 1")
    clock[0] += 1.0
    shown.show("t = 2")
    clock[0] += run_mod.PROGRESS_EVERY_S
    shown.show("t = 3")
    shown.end("t = 4")
    assert out.getvalue() == "t = 1\nt = 3\nt = 4\n"


def test_run_progress_on_a_terminal_is_rewritten_in_place():
    """GIVEN run's progress printer on a terminal WHEN lines come (one repeated) and the flight
    ends THEN each new line rewrites the last (carriage return, no newline, the repeat not
    printed) and the end leaves the last line with a newline."""
    from flightstack import run as run_mod

    class Tty(io.StringIO):
        def isatty(self) -> bool:
            return True

    out = Tty()
    shown = run_mod._ProgressOut(out)
    shown.show("t = 1")
    shown.show("t = 1")
    shown.show("t = 2")
    shown.end(None)
    assert out.getvalue() == "\rt = 1\rt = 2\rt = 2\n"

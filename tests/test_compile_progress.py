"""flightstack.accel.compile_progress: what the CLI prints while numba compiles."""

from __future__ import annotations

import io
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


def test_compilations_are_reported_and_cache_loads_are_not(tmp_path, monkeypatch):
    """GIVEN a module of 3 functions and an empty numba cache WHEN outer (calling inner) first
    runs inside compile_progress THEN a header, `compiling kernels: 1/3 outer`, `2/3 inner` and
    a summary of 2 of 3 are printed; WHEN fresh dispatchers load the same functions from the
    disk cache THEN nothing is printed."""
    name = f"cp_mod_{tmp_path.name.replace('-', '_')}"
    (tmp_path / f"{name}.py").write_text(SOURCE)
    monkeypatch.syspath_prepend(str(tmp_path))
    monkeypatch.setenv("FLIGHTSTACK_CACHE_DIR", str(tmp_path / "cache"))
    funcs = accel.compile_modules([name])
    out = io.StringIO()
    with accel.compile_progress(funcs, stream=out):
        assert funcs["outer"](1.5) == 4.0
    lines = out.getvalue().splitlines()
    assert lines[0].startswith("numba is compiling the kernels")
    assert lines[1:3] == ["  compiling kernels: 1/3 outer", "  compiling kernels: 2/3 inner"]
    assert lines[3].startswith("  compiled 2 of 3 kernel functions in ")
    assert len(lines) == 4

    sys.modules.pop(name)
    again = accel.compile_modules([name])
    out = io.StringIO()
    with accel.compile_progress(again, stream=out):
        assert again["outer"](1.5) == 4.0
    assert out.getvalue() == ""

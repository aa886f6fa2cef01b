"""The numba disk cache follows the sources: an edit to a callee in another file recompiles."""

import subprocess
import sys
import textwrap

import pytest

from flightstack import accel

pytestmark = pytest.mark.skipif(not accel.available(), reason="numba not installed")

CALLER = textwrap.dedent('''
    from kpkg.callee import scale


    def caller(x):
        return scale(x) + 1.0
''')


def _run(tmp_path, cache):
    code = ("import sys; sys.path.insert(0, sys.argv[1]);"
            "from flightstack.accel import compile_modules;"
            "k = compile_modules(['kpkg.callee', 'kpkg.caller']);"
            "print(k['caller'](2.0))")
    out = subprocess.run([sys.executable, "-c", code, str(tmp_path)], capture_output=True,
                         text=True, timeout=120, env={"FLIGHTSTACK_CACHE_DIR": str(cache),
                                                      "PATH": "/usr/bin:/bin",
                                                      "PYTHONPATH": ":".join(sys.path)})
    assert out.returncode == 0, out.stderr
    return float(out.stdout.split()[-1])


@pytest.mark.slow
def test_edit_to_callee_in_another_file_recompiles_caller(tmp_path):
    # GIVEN two kernel modules, the caller in one file, its callee in another, compiled and cached
    pkg = tmp_path / "kpkg"
    pkg.mkdir()
    (pkg / "__init__.py").write_text("")
    (pkg / "caller.py").write_text(CALLER)
    (pkg / "callee.py").write_text("def scale(x):\n    return 2.0 * x\n")
    cache = tmp_path / "cache"
    assert _run(tmp_path, cache) == 5.0
    assert any(cache.rglob("*.nbi")), "nothing was cached"
    assert _run(tmp_path, cache) == 5.0
    # WHEN only the callee's file changes (the caller's file stamp does not)
    (pkg / "callee.py").write_text("def scale(x):\n    return 3.0 * x\n")
    # THEN a fresh process sees the new callee through the caller
    assert _run(tmp_path, cache) == 7.0


def test_source_digest_changes_with_any_module(tmp_path):
    import types

    a = types.ModuleType("a")
    b = types.ModuleType("b")
    (tmp_path / "a.py").write_text("x = 1\n")
    (tmp_path / "b.py").write_text("y = 1\n")
    a.__file__, b.__file__ = str(tmp_path / "a.py"), str(tmp_path / "b.py")
    d0 = accel.source_digest([a, b])
    assert accel.source_digest([b, a]) == d0
    (tmp_path / "b.py").write_text("y = 2\n")
    assert accel.source_digest([a, b]) != d0

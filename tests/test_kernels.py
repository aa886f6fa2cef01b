"""``flightstack.kernels``: the kernel functions as a frozen attribute namespace, the same names
compiled or plain (docs/architecture.md "Layers": the compile layer)."""

from __future__ import annotations

import re
import types
from pathlib import Path

import pytest

from flightstack import accel
from flightstack.kernels import FIRMWARE_KERNEL_MODULES, KERNEL_MODULES, Kernel, kernel

REPO = Path(__file__).resolve().parents[1]


@pytest.mark.parametrize("modules", [KERNEL_MODULES, FIRMWARE_KERNEL_MODULES],
                         ids=["all", "firmware"])
def test_compiled_and_plain_kernels_hold_the_same_functions(modules):
    """GIVEN a kernel module list WHEN its kernel is taken compiled and plain THEN both expose
    the same names, exactly the functions those modules define (no NamedTuple class, nothing a
    module imports), and each compiled attribute is the twin of the plain one."""
    plain, comp = kernel(False, modules), kernel(True, modules)
    names = set(plain.functions())
    assert names == set(comp.functions())
    defined = {k for m in modules for k, v in vars(__import__(m, fromlist=["_"])).items()
               if isinstance(v, types.FunctionType) and v.__module__ == m}
    assert names == defined
    assert "solve3" in names and "PlantState" not in names and "NamedTuple" not in names
    for name in names:
        f = getattr(plain, name)
        assert isinstance(f, types.FunctionType)
        if accel.available():
            assert getattr(comp, name).py_func.__code__ is f.__code__


def test_the_firmware_kernel_has_no_plant():
    """GIVEN the firmware's kernel THEN the simulator's plant step and chain are not in it."""
    fw = kernel(False, FIRMWARE_KERNEL_MODULES)
    assert not hasattr(fw, "plant_rk4_step") and not hasattr(fw, "fly")
    assert hasattr(kernel(False), "plant_rk4_step")


def test_a_kernel_is_frozen_and_attribute_only():
    """GIVEN a kernel THEN its attributes cannot be set or deleted, it is not a mapping, and a
    function named like one of its methods is refused."""
    kern = kernel(False, FIRMWARE_KERNEL_MODULES)
    with pytest.raises(AttributeError):
        kern.solve3 = None
    with pytest.raises(AttributeError):
        del kern.solve3
    with pytest.raises(TypeError):
        kern["solve3"]  # noqa: B018
    with pytest.raises(ValueError, match="functions"):
        Kernel({"functions": len})


#: caller file -> (the name its kernel goes by, the modules of that kernel)
CALLERS = {
    "flightstack/firmware.py": ("kern", FIRMWARE_KERNEL_MODULES),
    "sitl/world.py": ("self.kern", KERNEL_MODULES),
    "flightstack/sim.py": ("k", KERNEL_MODULES),
}


def kernel_calls(source: str, var: str) -> set[str]:
    """The attributes called on ``var`` in ``source`` (``var.name(``)."""
    return set(re.findall(rf"(?<![\w.]){re.escape(var)}\.(\w+)\(", source))


@pytest.mark.parametrize("path", sorted(CALLERS))
def test_every_kernel_function_a_caller_names_exists(path):
    """GIVEN a module that calls kernel functions WHEN its ``kern.name(`` calls are read from
    the source THEN there are some and each names a function of the kernel it is given (the
    firmware's: no plant), so a misspelt or missing kernel fails here, not in flight."""
    var, modules = CALLERS[path]
    called = kernel_calls((REPO / path).read_text(), var)
    assert called
    missing = called - set(kernel(False, modules).functions())
    assert missing == set(), missing

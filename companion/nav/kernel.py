"""The per-sample kernel compiled by numba: the strapdown step and the covariance step's sums, one call per sample.

The kernel is :func:`companion.nav.strapdown.step_floats` itself, compiled with its helpers (the Earth model's radii
and gravity, the attitude composition) rebound to their compiled twins: one source, so the compiled and the Python
path agree to the bit (the compiler keeps IEEE semantics: no fastmath, no contraction into fused multiply-adds;
tests/test_kernel.py compares them on simulated and real flights). numba missing, failing to compile, or the
compiled kernel disagreeing with the Python one on a check sample: the Python function, with the reason in
:data:`STATUS`. ``NUMBA_DISABLE_JIT=1`` selects the Python path too. Compiled code is cached where
``NUMBA_CACHE_DIR`` says (the command line puts it under the state directory), so a restart loads, not compiles;
numba checks only each function's own file, so a cached kernel that fails the check sample (a constant changed in
earth.py) is cleared and compiled afresh once.
"""

from __future__ import annotations

import types
from collections.abc import Callable

try:
    import numba
except ImportError as e:  # an optional speed-up: the Python path is the same computation
    numba = None
    _NO_NUMBA = str(e)

#: which kernel :func:`compile_step` chose: "numba <version>", or "python: <why>"
STATUS = "python: not compiled yet"


def compile_step(step: Callable, rotate: Callable, exp_coeffs: Callable, earth: types.ModuleType) -> Callable:
    """The compiled twin of ``step`` (:func:`strapdown.step_floats`), or ``step`` itself when it cannot be had."""
    global STATUS
    if numba is None:
        STATUS = f"python: numba not importable ({_NO_NUMBA})"
        return step
    if numba.config.DISABLE_JIT:
        STATUS = "python: NUMBA_DISABLE_JIT is set"
        return step
    args, note = check_args(), ""
    try:
        compiled, parts = _build(step, rotate, exp_coeffs, earth)
        if compiled(*args) != step(*args):
            # numba keys each cached kernel by its own file: a constant changed in another module (earth.py) leaves
            # a stale kernel in the cache. Clear it and compile afresh, once.
            for d in parts:
                d._cache.flush()
            compiled, parts = _build(step, rotate, exp_coeffs, earth)
            note = " (its cache was stale: recompiled)"
            if compiled(*args) != step(*args):
                STATUS = "python: the compiled kernel differs from the Python one on the check sample"
                return step
    except Exception as e:  # any compiler failure: the Python path, and the reason kept
        STATUS = f"python: numba failed ({type(e).__name__}: {str(e).splitlines()[0] if str(e) else ''})"
        return step
    STATUS = f"numba {numba.__version__}{note}"
    return compiled


def _build(step: Callable, rotate: Callable, exp_coeffs: Callable, earth: types.ModuleType) -> tuple[Callable, list]:
    """The compiled step and every dispatcher it is made of (loaded from numba's cache when there)."""
    jit = numba.njit(cache=True, fastmath=False, nogil=True)
    j_earth = types.ModuleType(earth.__name__ + "_compiled")
    j_earth.radii, j_earth.gravity = jit(earth.radii), jit(earth.gravity)
    j_earth.OMEGA_IE_RPS = earth.OMEGA_IE_RPS
    j_exp = jit(exp_coeffs)
    j_rotate = jit(_rebind(rotate, {exp_coeffs.__name__: j_exp}))
    compiled = jit(_rebind(step, {"earth": j_earth, rotate.__name__: j_rotate}))
    return compiled, [j_earth.radii, j_earth.gravity, j_exp, j_rotate, compiled]


def _rebind(fn: Callable, names: dict[str, object]) -> Callable:
    """``fn`` with some of its globals replaced (its compiled helpers)."""
    g = {**fn.__globals__, **names}
    out = types.FunctionType(fn.__code__, g, fn.__name__, fn.__defaults__, fn.__closure__)
    out.__qualname__, out.__module__ = fn.__qualname__ + "_compiled", fn.__module__
    return out


def check_args() -> tuple:
    """One step's arguments that take every branch of the step (coning, sculling, the extrapolated velocity)."""
    v = (1e-3, -2e-3, 3e-3)
    C = ((0.36, 0.48, -0.8), (-0.8, 0.6, 0.0), (0.48, 0.64, 0.6))
    return (0.01, False, v, (0.01, -0.02, -0.098), (1e-5, 0.0, -1e-5), (1e-3, 2e-3, 0.0),
            True, v, (0.0, 0.01, -0.098), True, (10.0, -3.0, 0.5),
            0.8, 0.2, 120.0, (10.1, -3.1, 0.4), C, (0.0,) * 7)  # fmt: skip

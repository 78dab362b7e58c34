"""Compiled CasADi functions (adrctl.models.codegen): same numbers as the VM, cached, typed errors.

These tests run the system C compiler for real (gcc or cc on these machines); the models are
kept small (a cart-pole over 6 steps) so that each build takes a few seconds.
"""

from __future__ import annotations

import stat
import warnings
from pathlib import Path

import casadi as cs
import numpy as np
import pytest

from adrctl.errors import ConfigError, ModelError
from adrctl.models import cartpole, cartpole_upright
from adrctl.models.codegen import cache_dir, compile_functions, find_compiler
from adrctl.models.horizon import Evaluator, HorizonFunctions
from adrctl.solvers.nonlinear import NonlinearSafetyLayer

HORIZON = 6


@pytest.fixture
def cache(tmp_path, monkeypatch) -> Path:
    """A private cache directory (`ADRCTL_CACHE`) for each test."""
    monkeypatch.setenv("ADRCTL_CACHE", str(tmp_path / "cache"))
    return tmp_path / "cache" / "casadi"


def _logging_compiler(tmp_path: Path) -> tuple[str, Path]:
    """A C compiler that logs each of its command lines, then runs the real one."""
    real = find_compiler()
    log = tmp_path / "cc.log"
    script = tmp_path / "logcc"
    script.write_text(f'#!/bin/sh\necho "$@" >> {log}\nexec {" ".join(real)} "$@"\n')
    script.chmod(script.stat().st_mode | stat.S_IXUSR)
    return str(script), log


def test_compiled_functions_return_the_vms_numbers(cache):
    m = cartpole()
    functions = HorizonFunctions(m, cartpole_upright(m, horizon=HORIZON))
    rng = np.random.default_rng(0)
    x, U = 0.1 * rng.standard_normal(4), rng.standard_normal(HORIZON)
    lam = rng.standard_normal(functions.remaining_rows(0))
    vm = [o.copy() for o in Evaluator(functions.newton(0)).evaluate(x, U, lam)]
    functions.compile()
    compiled = functions.newton(0)
    assert compiled.name() == "cartpole_newton_0"
    assert len(list(cache.glob("*.so"))) == 1
    for a, b in zip(vm, Evaluator(compiled).evaluate(x, U, lam), strict=True):
        np.testing.assert_allclose(b, a, rtol=0, atol=1e-12 * (1 + np.abs(a).max()))


def test_compiled_layer_corrects_like_the_vm_layer(cache):
    m = cartpole()
    schedule = cartpole_upright(m, horizon=HORIZON)
    vm = NonlinearSafetyLayer(m, schedule)
    compiled = NonlinearSafetyLayer(m, schedule, compile=True)
    assert compiled.compiled and not vm.compiled
    rng = np.random.default_rng(1)
    worst = 0.0
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        for _ in range(5):
            vm.reset()
            compiled.reset()
            x = np.array([0.05, 0.05, 0.0, 0.0]) * rng.standard_normal(4)
            for t in range(HORIZON):
                a = rng.uniform(-1.0, 1.0, 1)
                got, want = compiled.correct(t, x, a), vm.correct(t, x, a)
                assert got.status == want.status
                worst = max(worst, float(np.abs(got.action - want.action).max()))
                x = m.step(x, want.action)
            assert np.abs(x[:2]).max() <= 1e-9  # the task holds on the model
    assert worst <= 1e-12


def test_the_library_is_built_once_then_loaded_from_the_cache(cache, tmp_path, monkeypatch):
    cc, log = _logging_compiler(tmp_path)
    monkeypatch.setenv("CC", cc)
    x, u = cs.SX.sym("x", 2), cs.SX.sym("u")
    groups = [
        [cs.Function("f_sq", [x, u], [x * x * u])],
        [cs.Function("f_sin", [x, u], [cs.sin(x) + u])],
    ]

    def compiles() -> int:
        return sum("-c" in line.split() for line in log.read_text().splitlines())

    first = compile_functions(groups, name="demo")
    assert compiles() == 2  # one compiler process per group
    log.write_text("")
    second = compile_functions(groups, name="demo")
    assert compiles() == 0
    for out in (first, second):
        np.testing.assert_allclose(np.array(out["f_sq"]([1.0, 2.0], 3.0)).ravel(), [3.0, 12.0])
        np.testing.assert_allclose(
            np.array(out["f_sin"]([0.0, 0.5], 1.0)).ravel(), [1.0, 1.0 + np.sin(0.5)]
        )
    assert cache_dir() == cache
    assert len(list(cache.glob("demo_*.so"))) == 1
    assert not list(cache.glob(".*tmp"))  # no partial file left behind


def test_a_changed_function_is_a_new_library(cache):
    x = cs.SX.sym("x")
    compile_functions([[cs.Function("g", [x], [2 * x])]], name="demo")
    out = compile_functions([[cs.Function("g", [x], [3 * x])]], name="demo")
    assert float(out["g"](2.0)) == 6.0
    assert len(list(cache.glob("demo_*.so"))) == 2


def test_compiler_failures_and_bad_options_raise_typed_errors(cache, tmp_path, monkeypatch):
    x = cs.SX.sym("x")
    f = cs.Function("h", [x], [x + 1])
    with pytest.raises(ModelError, match="unique"):
        compile_functions([[f], [f]], name="demo")
    monkeypatch.setenv("CC", str(tmp_path / "no-such-cc"))
    with pytest.raises(ConfigError, match="CC: expected a C compiler"):
        compile_functions([[f]], name="demo")
    failing = tmp_path / "failcc"
    failing.write_text('#!/bin/sh\necho "cc: error: it broke" >&2\nexit 1\n')
    failing.chmod(failing.stat().st_mode | stat.S_IXUSR)
    monkeypatch.setenv("CC", str(failing))
    with pytest.raises(ModelError, match="it broke"):
        compile_functions([[f]], name="demo")
    assert not cache.exists() or not list(cache.glob("*.so"))
    monkeypatch.delenv("CC")
    monkeypatch.setenv("PATH", str(tmp_path / "empty"))
    with pytest.raises(ConfigError, match="no C compiler found"):
        find_compiler()
    m = cartpole()
    with pytest.raises(ConfigError, match="compile: expected True or False"):
        NonlinearSafetyLayer(m, cartpole_upright(m, horizon=HORIZON), compile="yes")  # type: ignore[arg-type]


def test_a_large_build_warns_before_it_starts(cache, monkeypatch):
    from adrctl.models import codegen

    x = cs.SX.sym("x")
    f = cs.Function("big", [x], [cs.sin(x) * cs.cos(x)])
    monkeypatch.setattr(codegen, "LARGE_INSTRUCTIONS", f.n_instructions() - 1)
    with pytest.warns(codegen.CompileTimeWarning, match="instructions to compile"):
        compile_functions([[f]], name="demo")
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # cached: no build, no warning
        compile_functions([[f]], name="demo")


@pytest.mark.parametrize("damage", ["truncated", "empty", "foreign", "no_sidecar"])
def test_a_damaged_cached_library_is_rebuilt_never_loaded(cache, damage):
    # a truncated library crashed the process when loaded (SIGBUS) on every later run, an
    # empty one raised CasADi's RuntimeError for ever, a foreign one gave its numbers silently
    x = cs.SX.sym("x")
    compile_functions([[cs.Function("k", [x], [3 * x])]], name="other")
    compile_functions([[cs.Function("k", [x], [2 * x])]], name="demo")
    (library,) = cache.glob("demo_*.so")
    (foreign,) = cache.glob("other_*.so")
    good = library.read_bytes()
    if damage == "truncated":
        library.write_bytes(good[: len(good) // 2])
    elif damage == "empty":
        library.write_bytes(b"")
    elif damage == "foreign":
        library.write_bytes(foreign.read_bytes())
    else:
        library.with_name(library.name + ".sha256").unlink()
    out = compile_functions([[cs.Function("k", [x], [2 * x])]], name="demo")
    assert float(out["k"](2.0)) == 4.0
    assert library.with_name(library.name + ".sha256").read_text().strip()


def test_the_compilers_arguments_are_part_of_the_cache_key(cache, tmp_path, monkeypatch):
    # CC="gcc -Dcasadi_real=float" and CC=gcc shared one library (only the version line and
    # the flags were in the key): the second was served the first's wrong numbers
    cc, log = _logging_compiler(tmp_path)
    x = cs.SX.sym("x")
    f = cs.Function("k", [x], [x / 3])
    monkeypatch.setenv("CC", f"{cc} -DADRCTL_TEST_MARK=1")
    compile_functions([[f]], name="demo")
    monkeypatch.setenv("CC", cc)
    log.write_text("")
    compile_functions([[f]], name="demo")
    assert any("-c" in line.split() for line in log.read_text().splitlines())  # rebuilt
    assert len(list(cache.glob("demo_*.so"))) == 2


def test_an_unwritable_cache_and_a_bad_cc_are_typed_errors_before_any_build(
    cache, tmp_path, monkeypatch
):
    x = cs.SX.sym("x")
    f = cs.Function("k", [x], [x + 2])
    cache.parent.mkdir(parents=True)
    cache.write_text("a file where the folder should be")
    with pytest.raises(ConfigError, match=r"^compile: the cache folder .* cannot be written"):
        compile_functions([[f]], name="demo")
    monkeypatch.setenv("CC", "'gcc")
    with pytest.raises(ConfigError, match=r"^CC: expected a shell word list, got \"'gcc\""):
        compile_functions([[f]], name="demo")
    failing = tmp_path / "silentcc"
    failing.write_text("#!/bin/sh\nexit 3\n")
    failing.chmod(failing.stat().st_mode | stat.S_IXUSR)
    monkeypatch.setenv("CC", str(failing))
    cache.unlink()
    with pytest.raises(ModelError, match=r"(?s)exit status 3; .*silentcc.*\(no output\)"):
        compile_functions([[f]], name="demo")


def test_bad_groups_names_and_jobs_are_named_before_any_build(cache):
    x = cs.SX.sym("x")
    f = cs.Function("h", [x], [x + 1])
    for groups in ([], [[]], [[f, "g"]], "h"):  # the linker ran on [] ("no input files")
        with pytest.raises(ModelError, match="groups: expected a non-empty list"):
            compile_functions(groups, name="demo")  # type: ignore[arg-type]
    for name in ("sub/t9", "", "9lives", 3):  # "sub/t9" was CasADi's RuntimeError
        with pytest.raises(ConfigError, match="name: expected a C identifier"):
            compile_functions([[f]], name=name)  # type: ignore[arg-type]
    for jobs in ("2", 0, 1.5, True):  # "2" was a raw TypeError
        with pytest.raises(ConfigError, match="jobs: expected an integer >= 1"):
            compile_functions([[f]], name="demo", jobs=jobs)  # type: ignore[arg-type]
    assert not cache.exists() or not list(cache.glob("*.so"))

"""Compile CasADi functions to C once, cache the shared library on disk, load it back.

`compile_functions(groups, name=...)` turns groups of `casadi.Function`s (SX) into compiled
functions with the same names, inputs and outputs: CasADi's `CodeGenerator` writes one C file
per group, the system C compiler builds the files in parallel (one process per core) and links
them into one shared library, and `casadi.external` loads each function from it. The library
is cached under a key that is the SHA-256 of the generated sources, the compiler's command (with
its arguments) and version, its flags and the CasADi version, so a model and schedule are
compiled once per machine; later calls load the cached library in milliseconds. Each library
has a `.sha256` sidecar written after it; a library whose checksum does not match (truncated,
damaged, another file under its name) or that has no sidecar is rebuilt, never loaded.

Compiled evaluation returns the same numbers as CasADi's virtual machine (both evaluate the same
expression graph in the same order of operations; the tests compare them) and is about ten
times faster on large functions such as the nonlinear layer's Newton functions; the one-time
build takes seconds to minutes: about 30 s of compiler time for the planar quadrotor's 60
functions at `-O1` (T = 20, 0.2 M CasADi instructions, most in the Newton functions), and it
grows quickly with the horizon (the cart-pole task over T = 50 has 10.6 M instructions, about
half an hour). `CompileTimeWarning` says so before a build above `LARGE_INSTRUCTIONS`.

The cache directory is `$ADRCTL_CACHE/casadi`, else `$XDG_CACHE_HOME/adrctl/casadi`, else
`~/.cache/adrctl/casadi`. The compiler is `$CC`, else the first of `cc`, `gcc`, `clang` on the
PATH. Writes are atomic (a temporary directory, then `os.replace`), so concurrent processes
building the same library are safe: the last one to finish replaces an identical file.
"""

from __future__ import annotations

import hashlib
import os
import re
import shlex
import shutil
import subprocess
import tempfile
import warnings
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import casadi as cs

from adrctl._validation import check_integer
from adrctl.errors import ConfigError, ModelError

#: Instructions above which `compile_functions` warns of a long build (`CompileTimeWarning`).
LARGE_INSTRUCTIONS = 1_000_000

#: gcc -O1's pace on CasADi's generated code, one core (measured: the planar quadrotor's 60
#: functions, 0.2 M instructions, in about 30 s); for the warning's estimate only.
INSTRUCTIONS_PER_SECOND = 7_000


class CompileTimeWarning(UserWarning):
    """The functions to compile are large: the one-time build takes minutes."""


#: Optimisation flags of the compiled functions (-O1: about 10x CasADi's VM on the quadrotor's
#: Newton functions; -O2 is no faster there and compiles 30 % longer).
DEFAULT_FLAGS = ("-O1",)


def cache_dir() -> Path:
    """Where compiled libraries are cached (see the module docstring)."""
    root = os.environ.get("ADRCTL_CACHE")
    if root:
        return Path(root) / "casadi"
    xdg = os.environ.get("XDG_CACHE_HOME")
    base = Path(xdg) if xdg else Path.home() / ".cache"
    return base / "adrctl" / "casadi"


def find_compiler() -> list[str]:
    """The C compiler command: `$CC` (split like a shell word list), else cc, gcc or clang.

    Raises:
        ConfigError: none is found.
    """
    env = os.environ.get("CC")
    if env:
        try:
            words = shlex.split(env)
        except ValueError as exc:  # an unbalanced quote
            raise ConfigError(f"CC: expected a shell word list, got {env!r} ({exc})") from None
        if words and shutil.which(words[0]):
            return words
        raise ConfigError(f"CC: expected a C compiler on the PATH, got {env!r}")
    for name in ("cc", "gcc", "clang"):
        path = shutil.which(name)
        if path:
            return [path]
    raise ConfigError(
        "compile: no C compiler found (looked for $CC, cc, gcc, clang); install one or "
        "pass compile=False"
    )


def _version(compiler: list[str]) -> str:
    """The compiler's identity in the cache key: its whole command and its version line.

    The command's arguments count (`CC="gcc -ffast-math"` builds other code than `gcc`).
    """
    out = subprocess.run([*compiler, "--version"], capture_output=True, text=True, check=False)
    first = out.stdout.splitlines()[0] if out.stdout else ""
    return f"{shlex.join(compiler)}\0{first}"


def _run(command: list[str]) -> subprocess.Popen[str]:
    return subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)


def _check(proc: subprocess.Popen[str], what: str) -> None:
    output, _ = proc.communicate()
    if proc.returncode != 0:
        tail = "\n".join(output.splitlines()[-12:]) or "(no output)"
        command = shlex.join(str(a) for a in proc.args)  # type: ignore[union-attr]
        raise ModelError(
            f"compile: the C compiler failed on {what} (exit status {proc.returncode}; "
            f"{command[:300]}):\n{tail}"
        )


def _checksum(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _intact(library: Path) -> bool:
    """Whether `library` is the file its build wrote: its sidecar `.sha256` matches it.

    A truncated library crashed the process when loaded (SIGBUS), and a foreign or damaged
    one was loaded silently; neither passes here (the caller rebuilds it).
    """
    sidecar = library.with_name(library.name + ".sha256")
    try:
        return library.is_file() and sidecar.read_text().strip() == _checksum(library)
    except OSError:
        return False


def _writable_cache(directory: Path) -> None:
    """Raise `ConfigError` unless `directory` can hold the library (checked before a build)."""
    try:
        directory.mkdir(parents=True, exist_ok=True)
        with tempfile.NamedTemporaryFile(dir=directory, prefix=".probe-"):
            pass
    except OSError as exc:
        raise ConfigError(
            f"compile: the cache folder {str(directory)!r} cannot be written "
            f"({exc.strerror or exc}); set ADRCTL_CACHE to a writable folder, or pass "
            "compile=False"
        ) from None


def compile_functions(
    groups: Sequence[Sequence[Any]],
    *,
    name: str,
    flags: Sequence[str] = DEFAULT_FLAGS,
    jobs: int | None = None,
    directory: Path | None = None,
) -> dict[str, Any]:
    """The functions of `groups` compiled into one cached shared library, by name.

    Args:
        groups: lists of `casadi.Function`s; each list becomes one C file (one compiler
            process), so groups of similar size compile in parallel best. Names must be unique.
        name: a prefix for the library's file name (readable; the key makes it unique).
        flags: compiler flags besides `-shared -fPIC`.
        jobs: compiler processes at once (default: the usable cores).
        directory: the cache directory (default: `cache_dir()`).

    Returns:
        `{function name: compiled casadi.Function}`.

    Raises:
        ConfigError: no C compiler, `flags` not a list or tuple of strings, `name` not a C
            identifier, `jobs` not an integer >= 1.
        ModelError: `groups` not non-empty lists of functions, duplicate names, or the
            compiler failed (its last lines are in the message).
    """
    if not isinstance(flags, (list, tuple)) or not all(isinstance(f, str) for f in flags):
        raise ConfigError(
            f"flags: expected a sequence of compiler flags such as ['-O2'], got {flags!r}"
        )
    if not isinstance(name, str) or not re.fullmatch(r"[A-Za-z_][A-Za-z0-9_]*", name):
        raise ConfigError(
            f"name: expected a C identifier such as 'quadrotor' (it names C files and "
            f"symbols), got {name!r}"
        )
    if jobs is not None:
        jobs = check_integer("jobs", jobs, low=1, error=ConfigError)
    groups = list(groups) if isinstance(groups, (list, tuple)) else groups
    if (
        not isinstance(groups, list)
        or not groups
        or not all(
            isinstance(g, (list, tuple)) and g and all(isinstance(f, cs.Function) for f in g)
            for g in groups
        )
    ):
        raise ModelError(
            "groups: expected a non-empty list of non-empty lists of casadi.Function, got "
            f"{groups!r:.200}"
        )
    names = [f.name() for group in groups for f in group]
    if len(set(names)) != len(names):
        raise ModelError(f"compile: function names must be unique, got {names}")
    size = sum(f.n_instructions() for group in groups for f in group)
    compiler = find_compiler()
    flags = list(flags)
    directory = cache_dir() if directory is None else Path(directory)
    with tempfile.TemporaryDirectory(prefix="adrctl-cg-") as tmp:
        sources = []
        digest = hashlib.sha256()
        for key in (_version(compiler), " ".join(flags), cs.CasadiMeta.version()):
            digest.update(key.encode() + b"\0")
        for i, group in enumerate(groups):
            gen = cs.CodeGenerator(f"{name}_{i}.c", {"with_header": False})
            for f in group:
                gen.add(f)
            path = Path(gen.generate(tmp + os.sep))
            digest.update(path.read_bytes())
            sources.append(path)
        library = directory / f"{name}_{digest.hexdigest()[:24]}.so"
        if not _intact(library):
            _writable_cache(directory)
            if size > LARGE_INSTRUCTIONS:
                warnings.warn(
                    f"compile: {size:,} CasADi instructions to compile, about "
                    f"{size / INSTRUCTIONS_PER_SECOND / 60:.0f} min of compiler time (once: the "
                    "library is cached); a shorter horizon or compile=False avoids the wait",
                    CompileTimeWarning,
                    stacklevel=3,
                )
            _build(compiler, flags, sources, library, jobs or len(os.sched_getaffinity(0)))
    return {n: cs.external(n, str(library)) for n in names}


def _build(
    compiler: list[str], flags: list[str], sources: list[Path], library: Path, jobs: int
) -> None:
    """Compile `sources` in parallel (`jobs` at once), link them, move the library in place."""
    objects = [src.with_suffix(".o") for src in sources]
    pending = list(zip(sources, objects, strict=True))
    running: list[tuple[subprocess.Popen[str], Path]] = []
    try:
        while pending or running:
            while pending and len(running) < max(1, jobs):
                src, obj = pending.pop(0)
                cmd = [*compiler, "-c", "-fPIC", *flags, "-o", str(obj), str(src)]
                running.append((_run(cmd), src))
            proc, src = running.pop(0)
            _check(proc, src.name)
    finally:
        for proc, _ in running:
            proc.kill()
            proc.wait()
    library.parent.mkdir(parents=True, exist_ok=True)
    partial = library.with_name(f".{library.name}.{os.getpid()}.tmp")
    sidecar = library.with_name(library.name + ".sha256")
    sum_partial = sidecar.with_name(f".{sidecar.name}.{os.getpid()}.tmp")
    try:
        _check(_run([*compiler, "-shared", "-o", str(partial), *map(str, objects)]), library.name)
        sum_partial.write_text(_checksum(partial) + "\n")
        os.replace(partial, library)
        os.replace(sum_partial, sidecar)  # last: a library without its sidecar is rebuilt
    finally:
        partial.unlink(missing_ok=True)
        sum_partial.unlink(missing_ok=True)


__all__ = [
    "DEFAULT_FLAGS",
    "LARGE_INSTRUCTIONS",
    "CompileTimeWarning",
    "cache_dir",
    "compile_functions",
    "find_compiler",
]

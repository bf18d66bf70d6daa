"""The shape the core keeps so a newcomer can read it and Numba compiles it in seconds.

- no function of core/ over 100 lines, no Numba kernel with more than 12 parameters (buffers travel
  as the NamedTuples each module documents once);
- no IR-level inlining (`inline="always"`): Numba then types the callee again at every call site,
  which made one kernel take minutes to compile; `forceinline=True` has LLVM inline instead;
- parallel loops go through kernels/schedule.parallel_for (one listed prange kernel);
- the core never imports bpy;
- comments and docstrings describe the code as it is: no session diary, no "was X ms" history.
"""
import ast
import re

import pytest

from tests.support import ROOT

CORE = ROOT / "core"
MAX_LINES = 100
MAX_KERNEL_PARAMS = 12


def _core_files():
    return sorted(p for p in CORE.rglob("*.py") if "__pycache__" not in p.parts)


def _functions():
    for path in _core_files():
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                yield path, node


def _is_kernel(node) -> bool:
    """Compiled by Numba: @njit, core/kernels/jit.py's @kernel / @helper / @inlined, or an @intrinsic."""
    names = ("njit", "kernel", "helper", "inlined", "intrinsic", "streaming")
    return any(ast.unparse(d).split("(")[0] in names for d in node.decorator_list)


def test_every_function_is_under_100_lines():
    long = [f"{p.relative_to(ROOT)}:{n.lineno} {n.name} ({n.end_lineno - n.lineno + 1} lines)"
            for p, n in _functions() if n.end_lineno - n.lineno + 1 > MAX_LINES]
    assert not long, long


def test_no_kernel_takes_more_than_12_parameters():
    wide = [f"{p.relative_to(ROOT)}:{n.lineno} {n.name} ({len(n.args.args)} parameters)"
            for p, n in _functions() if _is_kernel(n) and len(n.args.args) + len(n.args.kwonlyargs) > MAX_KERNEL_PARAMS]
    assert not wide, wide


def test_kernels_are_found():
    """The two checks above see the kernels at all (they would pass vacuously otherwise)."""
    kernels = {n.name for _, n in _functions() if _is_kernel(n)}
    assert {"_temporal_kernel", "_spatial_kernel", "_blur_kernel", "_validate_kernel", "_classify_kernel",
            "_row_reproject", "_texel", "f32_bits"} <= kernels


def test_no_ir_level_inlining():
    hits = [f"{p.relative_to(ROOT)}:{i + 1}" for p in _core_files()
            for i, line in enumerate(p.read_text().splitlines()) if re.search(r"\binline\s*=\s*['\"]always", line)]
    assert not hits, hits


def test_the_core_never_imports_bpy():
    hits = []
    for path in _core_files():
        for node in ast.walk(ast.parse(path.read_text())):
            names = ([a.name for a in node.names] if isinstance(node, ast.Import) else
                     [node.module or ""] if isinstance(node, ast.ImportFrom) else [])
            hits += [f"{path.relative_to(ROOT)}:{node.lineno}" for n in names if n.split(".")[0] in ("bpy", "mathutils")]
    assert not hits, hits


HISTORY = re.compile(r"\b(first|second|third|fourth|fifth|sixth|seventh|eighth|ninth|tenth|this|last|earlier|"
                     r"previous|next) session\b|\d+(\.\d+)? *-> *\d+(\.\d+)? *ms|tried and reverted", re.IGNORECASE)


@pytest.mark.parametrize("folder", ["core", "sssr_addon", "tools", "docs"])
def test_comments_do_not_narrate_history(folder):
    """History belongs in git log and CHANGELOG.md (the brief's rule for comments and docs)."""
    hits = []
    for path in sorted((ROOT / folder).rglob("*")):
        if path.suffix not in (".py", ".md") or "__pycache__" in path.parts:
            continue
        for i, line in enumerate(path.read_text().splitlines()):
            if HISTORY.search(line):
                hits.append(f"{path.relative_to(ROOT)}:{i + 1}: {line.strip()[:100]}")
    assert not hits, hits


PRANGE_KERNELS = {"_validate_kernel"}  # the exception core/kernels/__init__.py gives the reason for


def _prange_loops():
    for path, fn in _functions():
        for loop in ast.walk(fn):
            if (isinstance(loop, ast.For) and isinstance(loop.iter, ast.Call)
                    and getattr(loop.iter.func, "id", "") == "prange"):
                yield path, fn, loop


def _is_streaming(fn) -> bool:
    return any(ast.unparse(d).split("(")[0] == "streaming" for d in fn.decorator_list)


def test_parallel_loops_go_through_parallel_for():
    """Kernels run their blocks on kernels/schedule.parallel_for's threads (nogil): a prange loop
    has Numba compile its body a second time; only the listed kernel keeps one, and the
    `@streaming` kernels (jit.py), whose loops are a few lines; those keep no other loop shape."""
    found = {fn.name for _, fn, _ in _prange_loops() if not _is_streaming(fn)}
    assert found == PRANGE_KERNELS, found
    for path, fn in _functions():
        if _is_streaming(fn):
            loops = [n for n in ast.walk(fn) if isinstance(n, ast.For)]
            assert loops and getattr(loops[0].iter.func, "id", "") == "prange", f"{path}:{fn.name}"


def test_no_prange_body_stores_through_a_tuple_field():
    """Numba 0.68's parfor lowering loses `out.field[i] = v` inside a prange loop (the store goes to
    a copy); such arrays are unpacked before the loop (core/kernels/__init__.py)."""
    bad = []
    for path, fn, loop in _prange_loops():
        for node in ast.walk(loop):
            targets = node.targets if isinstance(node, ast.Assign) else [node.target] if isinstance(node, ast.AugAssign) else []
            bad += [f"{path.relative_to(ROOT)}:{node.lineno} {ast.unparse(t)}" for t in targets
                    if isinstance(t, ast.Subscript) and isinstance(t.value, ast.Attribute)]
    assert not bad, bad


def test_the_tuple_field_rule_is_still_needed():
    """Pins the Numba behaviour the rule above works around: if this starts failing, Numba keeps
    such stores and the rule can go."""
    from typing import NamedTuple

    import numpy as np
    from numba import njit, prange

    class Out(NamedTuple):
        counts: np.ndarray

    @njit(parallel=True)
    def fill(out):
        for i in prange(out.counts.shape[0]):
            out.counts[i] = 5

    out = Out(np.zeros(4, np.int64))
    fill(out)
    assert not np.all(out.counts == 5)

"""Limits on the package's code, read from its sources with ``ast`` (STYLE.md, "Kernels and
glue" and "State that users read is public").

- (a) no module of fesph_fenicsx has more than :data:`MODULE_LINES` lines;
- (b) no function or method (compiled kernels included) has more than
  :data:`FUNCTION_LINES` lines, counted from its ``def`` line to its last line;
- (c) no compiled kernel (decorated with :func:`fesph_fenicsx.jit.kernel`, bare or called,
  or with ``numba.njit`` directly) has more than :data:`KERNEL_PARAMETERS` parameters;
- (d) no module assigns a bool constant to a name at module level (an implementation
  switch such as ``_ONE_CALL_SLIDE = True`` or ``HAVE_NUMBA = False``: the package has one
  implementation of each stage);
- (e) no module of the package imports or reads a private name (one leading underscore)
  of another module of the package, and no file under tests/ imports or reads a private
  name of the package. The module ``fesph_fenicsx._dolfinx`` is exempt: it is private to
  the package, but its functions are public names within it (it holds every
  DOLFINx-version-specific call, and tests build meshes with it).

**Exemptions (b) and (c)** must be explicit and narrow: the function's docstring has one
sentence that states the size and why it is kept. For (b) that sentence contains the
number of lines ("<number> lines", e.g. "One function of some 70 lines ...") and a reason
word (:data:`REASON_WORDS`: "because", "cost", "costs", "measured"); for (c) the number of
parameters ("<number> parameters" or "<number> arguments") and a reason word. A docstring
that merely mentions "lines" does not exempt a function.
"""

from __future__ import annotations

import ast
import functools
import re
from pathlib import Path

import pytest

import fesph_fenicsx

PACKAGE = Path(fesph_fenicsx.__file__).resolve().parent
TESTS = Path(__file__).resolve().parents[1]
MODULE_LINES = 800
FUNCTION_LINES = 80
KERNEL_PARAMETERS = 15
REASON_WORDS = ("because", "cost", "costs", "measured")
#: The private module whose functions are public within the package (module docstring).
ALLOWED_PRIVATE_MODULES = {"_dolfinx"}


@functools.cache
def package_modules() -> tuple[Path, ...]:
    return tuple(sorted(PACKAGE.rglob("*.py")))


def files_under_tests() -> list[Path]:
    return sorted(p for p in TESTS.rglob("*.py") if "__pycache__" not in p.parts)


@functools.cache
def parse(path: Path) -> ast.Module:
    return ast.parse(path.read_text(), filename=str(path))


def module_name(path: Path) -> str:
    """Dotted name of a package module: fesph_fenicsx.sph.rates."""
    rel = path.relative_to(PACKAGE.parent).with_suffix("")
    parts = list(rel.parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join(parts)


def is_private(name: str) -> bool:
    """One leading underscore, not a dunder (``__version__``, ``__all__``)."""
    return name.startswith("_") and not (name.startswith("__") and name.endswith("__"))


def sentences(doc: str) -> list[str]:
    return [s for s in re.split(r"(?<=[.!?])\s+(?=[A-Z])", " ".join(doc.split())) if s]


def exempt(doc: str | None, unit: str) -> bool:
    """Whether a docstring has one sentence with "<number> <unit>" and a reason word."""
    pattern = re.compile(rf"\b\d+\s+{unit}\b")
    for s in sentences(doc or ""):
        low = s.lower()
        if pattern.search(low) and any(re.search(rf"\b{w}\b", low) for w in REASON_WORDS):
            return True
    return False


def functions(tree: ast.AST):
    for node in ast.walk(tree):
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
            yield node


def is_compiled(fn: ast.FunctionDef) -> bool:
    """Decorated with ``kernel``/``jit.kernel`` (bare or called) or ``numba.njit``/``njit``."""
    for dec in fn.decorator_list:
        target = dec.func if isinstance(dec, ast.Call) else dec
        name = ast.unparse(target)
        if name.split(".")[-1] in ("kernel", "njit", "jit"):
            return True
    return False


def n_parameters(fn: ast.FunctionDef) -> int:
    a = fn.args
    return (len(a.posonlyargs) + len(a.args) + len(a.kwonlyargs) + (a.vararg is not None)
            + (a.kwarg is not None))


# -- the checks ---------------------------------------------------------------------------------


def test_the_checks_see_the_package():
    """The limits below read every module of the package (and so can fail)."""
    mods = {module_name(p) for p in package_modules()}
    assert {"fesph_fenicsx.sph.rates", "fesph_fenicsx.jit", "fesph_fenicsx.grid",
            "fesph_fenicsx.solver.simulation"} <= mods
    kernels = [fn.name for p in package_modules() for fn in functions(parse(p))
               if is_compiled(fn)]
    assert {"pair_loop", "pairs_within_reach", "cell_update"} <= set(kernels)


def test_exemption_rule():
    """The exemption needs the size with its unit and a reason in one sentence."""
    assert exempt("One function of some 70 lines, not a loop: a per-pair function cost "
                  "25 % more.", "lines")
    assert exempt("Kept as 90 lines because splitting it measured slower.", "lines")
    assert not exempt("Sums the lines of a matrix; this is fast because it is compiled.",
                      "lines")
    assert not exempt("A function of 90 lines.", "lines")
    assert not exempt("It has 90 lines. Splitting it would cost time.", "lines")
    assert exempt("It takes 17 arguments because a tuple would cost a typing call.",
                  "(?:parameters|arguments)")


def test_no_module_is_too_long():
    """(a) Every module of the package has at most MODULE_LINES lines."""
    long = {str(p.relative_to(PACKAGE.parent)): n for p in package_modules()
            if (n := len(p.read_text().splitlines())) > MODULE_LINES}
    assert long == {}, f"modules over {MODULE_LINES} lines: {long}"


def long_functions(paths) -> dict[str, int]:
    """(b) The functions over FUNCTION_LINES lines that their docstring does not exempt."""
    return {f"{path.name}:{fn.lineno} {fn.name}": n
            for path in paths for fn in functions(parse(path))
            if (n := fn.end_lineno - fn.lineno + 1) > FUNCTION_LINES
            and not exempt(ast.get_docstring(fn), "lines")}


def wide_kernels(paths) -> dict[str, int]:
    """(c) The compiled kernels over KERNEL_PARAMETERS parameters that their docstring does
    not exempt."""
    return {f"{path.name}:{fn.lineno} {fn.name}": n_parameters(fn)
            for path in paths for fn in functions(parse(path))
            if is_compiled(fn) and n_parameters(fn) > KERNEL_PARAMETERS
            and not exempt(ast.get_docstring(fn), "(?:parameters|arguments)")}


def test_no_function_is_too_long():
    """(b) Every function and method has at most FUNCTION_LINES lines from its def line to
    its last line, unless its docstring exempts it (module docstring)."""
    long = long_functions(package_modules())
    assert long == {}, f"functions over {FUNCTION_LINES} lines: {long}"


def test_no_kernel_has_too_many_parameters():
    """(c) Every compiled kernel has at most KERNEL_PARAMETERS parameters, unless its
    docstring exempts it (module docstring)."""
    wide = wide_kernels(package_modules())
    assert wide == {}, f"kernels with over {KERNEL_PARAMETERS} parameters: {wide}"


def module_level_statements(body):
    """The statements run at import: the module's, and those inside its module-level
    if/try/with/for blocks (not inside functions or classes)."""
    for node in body:
        yield node
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)):
            continue
        for field in ("body", "orelse", "finalbody"):
            yield from module_level_statements(getattr(node, field, []) or [])
        for handler in getattr(node, "handlers", []) or []:
            yield from module_level_statements(handler.body)


def bool_constants(node: ast.AST) -> list[str]:
    """Names that a module-level statement binds to True or False."""
    if isinstance(node, ast.Assign):
        targets, value = node.targets, node.value
    elif isinstance(node, ast.AnnAssign) and node.value is not None:
        targets, value = [node.target], node.value
    else:
        return []
    out = []
    for t in targets:
        pairs = [(t, value)]
        if isinstance(t, ast.Tuple) and isinstance(value, ast.Tuple):
            pairs = list(zip(t.elts, value.elts))
        for tgt, val in pairs:
            if (isinstance(tgt, ast.Name) and isinstance(val, ast.Constant)
                    and isinstance(val.value, bool)):
                out.append(tgt.id)
    return out


def switches(paths) -> list[str]:
    """(d) The names bound to True or False at module level."""
    return [f"{path.name}:{node.lineno} {name}" for path in paths
            for node in module_level_statements(parse(path).body)
            for name in bool_constants(node)]


def test_no_module_level_switch():
    """(d) No module binds a name to True or False at module level (at import, in
    module-level if/try/with blocks too): such a flag picks one of two implementations."""
    flags = switches(package_modules())
    assert flags == [], f"module-level bool constants (implementation switches): {flags}"


@functools.cache
def private_defined() -> frozenset[str]:
    """Every private name the package defines: module-level names, class attributes and
    ``self._x`` attributes (what a test must not read)."""
    names = set()
    for path in package_modules():
        if path.stem in ALLOWED_PRIVATE_MODULES:  # (it mirrors DOLFINx's own _cpp_object)
            continue
        tree = parse(path)
        for node in ast.walk(tree):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)):
                names.add(node.name)
            elif isinstance(node, ast.Name) and isinstance(node.ctx, ast.Store):
                names.add(node.id)
            elif isinstance(node, ast.Attribute) and isinstance(node.ctx, ast.Store):
                names.add(node.attr)
            elif isinstance(node, ast.Constant) and isinstance(node.value, str) \
                    and re.fullmatch(r"_[A-Za-z]\w*", node.value):
                names.add(node.value)  # __slots__ entries, setattr names
    return frozenset(n for n in names if is_private(n) and n != "_") - ALLOWED_PRIVATE_MODULES


def package_module_aliases(tree: ast.Module, path: Path | None) -> set[str]:
    """Local names bound to a module of the package (``from . import kernels``,
    ``from fesph_fenicsx import output``, ``import fesph_fenicsx.sph as sph``)."""
    modules = {module_name(p) for p in package_modules()}
    out = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for a in node.names:
                if a.name.split(".")[0] == "fesph_fenicsx":
                    out.add(a.asname or a.name.split(".")[0])
        elif isinstance(node, ast.ImportFrom):
            base = resolve(node, path)
            for a in node.names:
                if base and f"{base}.{a.name}" in modules:
                    out.add(a.asname or a.name)
    return out


def resolve(node: ast.ImportFrom, path: Path | None) -> str:
    """The absolute module of a ``from ... import`` in the package module ``path`` (a file
    outside the package: absolute imports only)."""
    if node.level == 0:
        return node.module or ""
    if path is None:
        return ""
    pkg = module_name(path).split(".")
    if path.name != "__init__.py":
        pkg = pkg[:-1]
    pkg = pkg[:len(pkg) - (node.level - 1)]
    return ".".join(pkg + ([node.module] if node.module else []))


def private_uses(path: Path, in_package: bool, defined: set[str]) -> list[str]:
    """Imports of private package names and reads of ``module._x`` / ``obj._x`` (tests: any
    private name the package defines) in one file."""
    tree = parse(path)
    here = module_name(path) if in_package else ""
    aliases = package_module_aliases(tree, path if in_package else None)
    own = path if in_package else None
    found = []
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom):
            base = resolve(node, own)
            if base.split(".")[0] != "fesph_fenicsx":
                continue
            for part in base.split(".")[1:]:
                if is_private(part) and part not in ALLOWED_PRIVATE_MODULES:
                    found.append(f"{node.lineno}: from {base} import ...")
            for a in node.names:
                if is_private(a.name) and a.name not in ALLOWED_PRIVATE_MODULES \
                        and (not in_package or base != here):
                    found.append(f"{node.lineno}: from {base} import {a.name}")
        elif isinstance(node, ast.Import):
            for a in node.names:
                parts = a.name.split(".")
                if parts[0] == "fesph_fenicsx" and any(
                        is_private(p) and p not in ALLOWED_PRIVATE_MODULES for p in parts):
                    found.append(f"{node.lineno}: import {a.name}")
        elif isinstance(node, ast.Attribute) and is_private(node.attr):
            root = node.value
            while isinstance(root, ast.Attribute):
                root = root.value
            on_module = isinstance(node.value, (ast.Name, ast.Attribute)) and isinstance(
                root, ast.Name) and root.id in aliases
            if on_module and node.attr not in ALLOWED_PRIVATE_MODULES:
                found.append(f"{node.lineno}: {ast.unparse(node)}")
            elif not in_package and node.attr in defined and not (
                    isinstance(node.value, ast.Name) and node.value.id in ("self", "cls")):
                found.append(f"{node.lineno}: {ast.unparse(node)}")
    return found


def test_package_uses_no_private_name_of_another_module():
    """(e) No module of the package imports a private name of another of its modules, or
    reads one as ``module._x`` (``_dolfinx`` exempt, module docstring)."""
    found = {str(p.relative_to(PACKAGE.parent)): uses for p in package_modules()
             if (uses := private_uses(p, True, set()))}
    assert found == {}, found


@pytest.mark.parametrize("path", files_under_tests(), ids=lambda p: str(p.relative_to(TESTS)))
def test_tests_use_no_private_name_of_the_package(path):
    """(e) No file under tests/ imports a private name of the package, reads ``module._x``
    of a package module, or reads an attribute whose name is a private name the package
    defines (``sim._plan``, ``particles._buf``); ``_dolfinx`` exempt."""
    uses = private_uses(path, False, private_defined())
    assert uses == [], f"{path.relative_to(TESTS)} uses private names: {uses}"


def test_the_checks_find_what_they_look_for(tmp_path):
    """(b)-(d) on a made-up module: a long function (and a long one its docstring exempts),
    wide kernels (bare and called decorator) and implementation switches are found."""
    body = "".join(f"    x{k} = {k}\n" for k in range(FUNCTION_LINES))
    args = ", ".join(f"a{k}" for k in range(KERNEL_PARAMETERS + 1))
    reason = (f'    """Kept whole: {FUNCTION_LINES + 2} lines, because a split cost 20 %."""\n')
    src = tmp_path / "probe.py"
    src.write_text(
        "from fesph_fenicsx.jit import kernel\n"
        "_FUSED = True\n"
        "try:\n    import numba\n    HAVE_NUMBA: bool = True\n"
        "except ImportError:\n    HAVE_NUMBA = False\n"
        "A, B = 1, False\n"
        f"def long_one():\n{body}"
        f"def long_but_exempt():\n{reason}{body}"
        f"@kernel\ndef wide({args}):\n    return 0\n"
        f"@kernel(inline=True)\ndef wide_too({args}):\n    return 0\n")
    parse.cache_clear()
    assert list(long_functions([src])) == ["probe.py:9 long_one"]
    assert sorted(k.split()[1] for k in wide_kernels([src])) == ["wide", "wide_too"]
    assert [k.split()[1] for k in switches([src])] == ["_FUSED", "HAVE_NUMBA", "HAVE_NUMBA",
                                                       "B"]


def test_the_private_name_check_finds_private_names(tmp_path):
    """The check of (e) flags the forms it is meant to flag, and lets _dolfinx through."""
    src = tmp_path / "test_probe.py"
    src.write_text("from fesph_fenicsx.sph.rates import _NO_PARAMETERS\n"
                   "from fesph_fenicsx import _dolfinx, grid\n"
                   "import fesph_fenicsx.sph.neighbours as nb\n"
                   "x = nb._NO_IDS\n"
                   "y = grid._clamped\n"
                   "def f(sim, ps):\n"
                   "    return sim._plan, ps._buf, _dolfinx.meshtags\n")
    uses = private_uses(src, False, private_defined())
    assert len(uses) == 5, uses

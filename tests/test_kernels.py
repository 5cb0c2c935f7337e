"""The kernels package's conventions (kernels/__init__.py)."""

import ast
from pathlib import Path

import kernels

KERNELS = Path(kernels.__file__).parent


def _is_taichi(fn):
    """True for a function decorated @ti.func or @ti.kernel."""
    return any(isinstance(d, ast.Attribute) and d.attr in ("func", "kernel")
               for d in fn.decorator_list)


def _fields_of(fn):
    """Names of fn's ti.template() parameters (fields passed in)."""
    return {a.arg for a in fn.args.args + fn.args.kwonlyargs
            if a.annotation is not None and "template" in ast.unparse(a.annotation)}


def _root(node):
    """The expression a chain of subscripts starts from: ``s.omega`` of ``s.omega[i][0]``."""
    while isinstance(node, ast.Subscript):
        node = node.value
    return node


def augmented_field_updates(source):
    """(line, text) of each ``field[...] op= x`` in the Taichi functions of ``source``: an
    element of an attribute (``s.omega[i]``, ``self.count[b]``) or of a template parameter.
    Elements of local vectors (``d[0] -= ...``) are not fields."""
    found = []
    for fn in ast.walk(ast.parse(source)):
        if not (isinstance(fn, ast.FunctionDef) and _is_taichi(fn)):
            continue
        fields = _fields_of(fn)
        for node in ast.walk(fn):
            if isinstance(node, ast.AugAssign) and isinstance(node.target, ast.Subscript):
                root = _root(node.target)
                if isinstance(root, ast.Attribute) or (isinstance(root, ast.Name)
                                                       and root.id in fields):
                    found.append((node.lineno, ast.unparse(node)))
    return found


def test_the_scan_finds_field_updates_and_skips_locals():
    source = '''
@ti.func
def f(force: ti.template(), i, x):
    d = ti.Vector([0.0, 0.0])
    d[0] -= x
    force[i] += x
    self.s.omega[i][0] *= 2.0
'''
    assert [line for line, _ in augmented_field_updates(source)] == [6, 7]


def test_no_augmented_assignment_to_a_field_element():
    """``f[i] += x`` is an atomic add where the index is not the parallel loop's own (the
    team's loops): a compare-and-swap loop per f64 component. Shared values use an explicit
    ``ti.atomic_*``."""
    found = {p.name: augmented_field_updates(p.read_text()) for p in KERNELS.glob("*.py")}
    assert {name: hits for name, hits in found.items() if hits} == {}

"""The package's layers (DESIGN.md): imports point down only.

Every ``import afm_lab.X`` anywhere in a module (lazy imports inside functions too) must
name a layer at or below the module's own. The CLI sits on top and may use anything.
"""

import ast
from pathlib import Path

import afm_lab

ROOT = Path(afm_lab.__file__).parent

#: Higher numbers may import lower (or equal) ones.
LAYERS = {
    "__init__": 0, "__main__": 9, "errors": 0, "clock": 0, "fgen_script": 0, "config": 0,
    "data": 0, "__version__": 0, "parsing": 0,
    "sim": 1,
    "instruments": 2,
    "analysis": 3,
    "drive": 4, "zcontrol": 4, "acquisition": 4, "runfile": 4,
    "experiments": 5,
    "ui": 6,
    "cli": 9,
}


def _layer_of(module: str) -> int:
    top = module.split(".")[1] if module.startswith("afm_lab.") else "__init__"
    assert top in LAYERS, f"module {module} is in no layer; add it to LAYERS"
    return LAYERS[top]


def _imports(path: Path) -> list[tuple[int, str]]:
    tree = ast.parse(path.read_text(encoding="utf-8"))
    found = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            found += [(node.lineno, a.name) for a in node.names if a.name.startswith("afm_lab")]
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            if node.module.startswith("afm_lab"):
                if node.module == "afm_lab":
                    found += [(node.lineno, f"afm_lab.{a.name}") for a in node.names]
                else:
                    found.append((node.lineno, node.module))
    return found


def test_every_import_points_down():
    violations = []
    for path in sorted(ROOT.rglob("*.py")):
        rel = path.relative_to(ROOT.parent).with_suffix("")
        module = ".".join(rel.parts)
        own = _layer_of(module)
        for lineno, target in _imports(path):
            if target == "afm_lab" or target == "afm_lab.__init__":
                continue
            if _layer_of(target) > own:
                violations.append(f"{path.relative_to(ROOT.parent)}:{lineno} imports {target}")
    assert not violations, "imports that point up:\n" + "\n".join(violations)


def test_gui_holds_no_physics_or_instrument_backends():
    """The GUI calls the layers below through their public modules; it never imports the
    numba kernels or a concrete instrument backend directly."""
    forbidden = ("afm_lab.sim.kernels", "afm_lab.sim.stream_kernel", "afm_lab.sim.forces",
                 "afm_lab.instruments.ni_", "afm_lab.instruments.visa_", "afm_lab.instruments.sim_")
    bad = []
    for path in sorted((ROOT / "ui").rglob("*.py")):
        for lineno, target in _imports(path):
            if target.startswith(forbidden):
                bad.append(f"{path.name}:{lineno} imports {target}")
    assert not bad, "\n".join(bad)

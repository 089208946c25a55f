"""The package's layers (docs/architecture.md, "Layers"): imports point down only.

Every ``import afm_lab.X`` anywhere in a module (lazy imports inside functions too) must
name a layer at or below the module's own. The CLI sits on top and may use anything.
"""

import ast
from pathlib import Path

import pytest

import afm_lab

ROOT = Path(afm_lab.__file__).parent

#: Higher numbers may import lower (or equal) ones.
LAYERS = {
    "__init__": 0, "__main__": 9, "errors": 0, "clock": 0, "fgen_script": 0, "config": 0,
    "data": 0, "__version__": 0, "parsing": 0, "provenance": 0, "files": 0, "interrupts": 0,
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
    forbidden = ("afm_lab.sim.physics.kernels", "afm_lab.sim.physics.stream_kernel", "afm_lab.sim.physics.forces",
                 "afm_lab.instruments.ni_", "afm_lab.instruments.visa_", "afm_lab.instruments.sim_")
    bad = []
    for path in sorted((ROOT / "ui").rglob("*.py")):
        for lineno, target in _imports(path):
            if target.startswith(forbidden):
                bad.append(f"{path.name}:{lineno} imports {target}")
    assert not bad, "\n".join(bad)


#: Modules outside ``afm_lab/sim/`` that may import the virtual plant or the emulators:
#: the simulated backends (they are the instrument side of the plant), the rig builder
#: (only inside functions, when a simulated instrument is built) and ``serve-sim``.
PLANT_IMPORTERS = {"afm_lab.instruments.sim_fgen", "afm_lab.instruments.sim_scope",
                   "afm_lab.instruments.sim_daq", "afm_lab.instruments.sim_positioner"}
LAZY_PLANT_IMPORTERS = {"afm_lab.instruments.rig", "afm_lab.instruments.daq_process", "afm_lab.cli.visa_cmds"}
EMULATOR_IMPORTERS = {"afm_lab.cli.visa_cmds"}


def _module_name(path: Path) -> str:
    return ".".join(path.relative_to(ROOT.parent).with_suffix("").parts)


def _top_level_imports(path: Path) -> set[str]:
    tree = ast.parse(path.read_text(encoding="utf-8"))
    names = set()
    for node in tree.body:
        if isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names.add(node.module)
        elif isinstance(node, ast.Import):
            names.update(a.name for a in node.names)
    return names


def test_sim_has_four_rooms():
    """``sim/`` holds physics, the plant, the emulators and simulated imaging, nothing
    else at its top."""
    sim = ROOT / "sim"
    top = sorted(p.name for p in sim.iterdir() if not p.name.startswith("__pycache__"))
    assert top == ["__init__.py", "emulators", "imaging", "physics", "plant"], top


@pytest.mark.parametrize("room", ["physics", "imaging"])
def test_physics_and_imaging_import_no_plant_or_emulator(room):
    """Simulated imaging builds on the physics core alone, as the physics does."""
    bad = []
    for path in sorted((ROOT / "sim" / room).rglob("*.py")):
        for lineno, target in _imports(path):
            if target.startswith(("afm_lab.sim.plant", "afm_lab.sim.emulators")):
                bad.append(f"{path.name}:{lineno} imports {target}")
    assert not bad, "\n".join(bad)


def test_plant_and_emulators_imported_only_where_allowed():
    """Nothing outside ``sim/`` imports ``sim.plant`` or ``sim.emulators`` except the
    simulated backends, the rig builder (lazily) and the command that serves them; the
    hardware drivers (ni_*, visa_*) import neither."""
    bad = []
    for path in sorted(ROOT.rglob("*.py")):
        module = _module_name(path)
        if module.startswith("afm_lab.sim"):
            continue
        top = _top_level_imports(path)
        for lineno, target in _imports(path):
            plant = target.startswith("afm_lab.sim.plant")
            emulator = target.startswith("afm_lab.sim.emulators")
            if not (plant or emulator):
                continue
            if emulator and module in EMULATOR_IMPORTERS:
                continue
            if plant and module in PLANT_IMPORTERS:
                continue
            if plant and module in LAZY_PLANT_IMPORTERS and target not in top:
                continue
            bad.append(f"{module}:{lineno} imports {target}")
    assert not bad, "\n".join(bad)


def test_rig_builder_imports_no_simulator_at_module_level():
    top = _top_level_imports(ROOT / "instruments" / "rig.py")
    assert not {t for t in top if t.startswith(("afm_lab.sim", "afm_lab.instruments.sim_"))}, top

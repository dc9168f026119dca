"""The package layers: a module may import only from its own package or from a lower layer.

The order (bottom first) is written here and drawn in docs/architecture.md ("Layers"). Every
import counts, also the lazy ones inside functions: a lazy import is still a dependency. The
command-line modules (``cli.py``, ``cli_common.py``, ``*_cli.py`` and each package's ``cli.py``)
sit on top, whatever package they live in: they only parse options and call the layers below.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parents[1] / "peghole"

LAYERS: list[tuple[str, ...]] = [
    ("errors",),                      # PegholeError and its subclasses
    ("spatial",),                     # SE(3) and SO(3)
    ("robots", "cad", "sensors"),     # robot models and interface, workpieces, cameras and their optics
    ("config", "control"),            # the perception/scene configs; observer, admittance, CLIK, skill
    ("calibration",),                 # intrinsics, hand-eye, target images
    ("perception",),                  # preprocess, reconstruct, registration, localize, holes, template, segment
    ("sim", "hardware"),              # the MuJoCo cells and scans; the real drivers
    ("cell",),                        # the cells: config + run(config, seed) -> result + report, the registry
    ("campaign",),                    # many trials of a cell
    ("commands",),                    # typer commands and `peghole doctor`
]
LEVEL = {name: i for i, names in enumerate(LAYERS) for name in names}


def layer_of(module: str) -> str:
    """The layer name of ``peghole.<...>`` (a top-level module or a subpackage)."""
    parts = module.split(".")
    if parts[-1] in ("cli", "cli_common") or parts[-1].endswith("_cli") or parts[1] == "doctor":
        return "commands"
    return parts[1]


def _module_name(path: Path, root: Path = PACKAGE.parent) -> str:
    rel = path.relative_to(root).with_suffix("")
    parts = list(rel.parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _imports(path: Path, root: Path = PACKAGE.parent) -> list[tuple[int, str]]:
    """(line, absolute module) of every peghole import in the file, lazy ones included."""
    tree = ast.parse(path.read_text(), str(path))
    here = _module_name(path, root).split(".")
    package = here if path.name == "__init__.py" else here[:-1]
    out = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out += [(node.lineno, a.name) for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package[:len(package) - (node.level - 1)]
                mod = ".".join(base + ([node.module] if node.module else []))
            else:
                mod = node.module or ""
            # `from peghole import spatial` imports the submodule spatial (`__version__` is no module)
            out += [(node.lineno, f"{mod}.{a.name}" if mod == "peghole" else mod) for a in node.names
                    if mod != "peghole" or _is_module(root / "peghole", a.name)]
    return [(line, m) for line, m in out if m.startswith("peghole.")]


def _is_module(package: Path, name: str) -> bool:
    return (package / f"{name}.py").exists() or (package / name / "__init__.py").exists()


def test_every_package_has_a_layer():
    names = {p.stem if p.is_file() else p.name for p in PACKAGE.iterdir()
             if (p.suffix == ".py" and p.stem != "__init__") or (p / "__init__.py").exists()}
    missing = sorted(n for n in names if layer_of(f"peghole.{n}") not in LEVEL)
    assert not missing, f"add these to LAYERS in tests/test_layers.py and docs/architecture.md: {missing}"


def test_no_module_imports_a_higher_or_sibling_layer():
    bad = []
    for path in sorted(PACKAGE.rglob("*.py")):
        if path == PACKAGE / "__init__.py":
            continue
        src = layer_of(_module_name(path))
        for line, mod in _imports(path):
            dst = layer_of(mod)
            if dst == src:
                continue
            if LEVEL[dst] >= LEVEL[src]:
                bad.append(f"{path.relative_to(PACKAGE.parent)}:{line} ({src}) imports {mod} ({dst})")
    assert not bad, "imports against the layer order:\n" + "\n".join(bad)


@pytest.mark.parametrize("module,layer", [("peghole.cell.cycle_cli", "commands"), ("peghole.calibration.cli", "commands"),
                                          ("peghole.sim.scan", "sim"), ("peghole.doctor", "commands")])
def test_layer_of(module, layer):
    assert layer_of(module) == layer


def test_the_check_sees_a_violation(tmp_path):
    """The checker itself: an upward import is found (so the test above can fail)."""
    f = PACKAGE / "sensors" / "camera.py"
    src = f.read_text() + "\nfrom peghole.cell import registry  # noqa\n"
    fake = tmp_path / "peghole" / "sensors"
    fake.mkdir(parents=True)
    (fake / "camera.py").write_text(src)
    found = [m for _, m in _imports(fake / "camera.py", tmp_path)]
    assert "peghole.cell" in found and LEVEL[layer_of("peghole.cell")] > LEVEL["sensors"]

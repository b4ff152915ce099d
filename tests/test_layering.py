"""The package's import layers: data flows one way (envs + policies -> rollout -> ... -> cli) and a room
imports only rooms below it, never a sibling of its own layer or one above; the ground floor imports no
room. Every import counts, those inside functions too."""

import ast
import shutil
from graphlib import CycleError, TopologicalSorter
from pathlib import Path

import vlashield

PACKAGE = Path(vlashield.__file__).parent
GROUND = ("config", "fitting", "io", "layout", "seeds", "stages", "stats")  # modules at the package root
LAYERS = (  # lowest first; rooms of one layer do not import each other
    ("ground",),
    ("envs",),
    ("policies",),
    ("rollout",),
    ("risk", "training"),
    ("correction", "rectification"),
    ("recovery",),
    ("shield",),
    ("evaluation",),
    ("report",),
    ("pipeline",),
    ("cli",),
)
LEVEL = {room: i for i, rooms in enumerate(LAYERS) for room in rooms}


def module_name(root: Path, path: Path) -> str:
    parts = path.relative_to(root.parent).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def imports(root: Path) -> dict[str, set[str]]:
    """module -> the package modules it imports (``from vlashield import seeds`` names the module)."""
    modules = {module_name(root, p): p for p in root.rglob("*.py")}
    found: dict[str, set[str]] = {}
    for name, path in modules.items():
        package = name if path.name == "__init__.py" else name.rpartition(".")[0]
        targets = set()
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.Import):
                targets |= {a.name for a in node.names}
            elif isinstance(node, ast.ImportFrom):
                base = node.module or ""
                if node.level:
                    up = package.split(".")[: len(package.split(".")) - node.level + 1]
                    base = ".".join([*up, base] if base else up)
                targets |= {f"{base}.{a.name}" if f"{base}.{a.name}" in modules else base for a in node.names}
        found[name] = {t for t in targets if t.split(".")[0] == root.name and t != root.name}
    return found


def room(module: str) -> str:
    parts = module.split(".")
    top = parts[1] if len(parts) > 1 else "ground"
    return "ground" if top in GROUND else top


def violations(root: Path) -> list[str]:
    """Every import of a room at or above the importer's layer that is not its own room."""
    bad = []
    for module, targets in sorted(imports(root).items()):
        for target in sorted(targets):
            a, b = room(module), room(target)
            if a not in LEVEL or b not in LEVEL:
                bad.append(f"{module} -> {target}: room {a if a not in LEVEL else b!r} is in no layer")
            elif a != b and LEVEL[b] >= LEVEL[a]:
                bad.append(f"{module} ({a}) imports {target} ({b}), which is not below it")
    return bad


def test_every_room_is_in_a_layer():
    rooms = {p.name for p in PACKAGE.iterdir() if (p / "__init__.py").exists()}
    modules = {p.stem for p in PACKAGE.glob("*.py")} - {"__init__"}
    assert rooms | (modules - set(GROUND)) | {"ground"} == set(LEVEL)
    assert set(GROUND) <= modules


def test_imports_follow_the_layers():
    assert violations(PACKAGE) == []


def _copy(tmp_path: Path) -> Path:
    copy = tmp_path / PACKAGE.name
    shutil.copytree(
        PACKAGE,
        copy,
        ignore=lambda d, names: [n for n in names if not n.endswith(".py") and not Path(d, n).is_dir()],
    )
    return copy


def test_a_planted_upward_import_fails(tmp_path):
    copy = _copy(tmp_path)
    (copy / "risk" / "planted.py").write_text("def f():\n    from vlashield.cli.main import main\n")
    assert violations(copy) == [
        "vlashield.risk.planted (risk) imports vlashield.cli.main (cli), which is not below it"
    ]


def test_a_planted_sibling_import_and_ground_import_fail(tmp_path):
    copy = _copy(tmp_path)
    (copy / "training" / "planted.py").write_text("from vlashield.risk import model\n")
    (copy / "stats.py").write_text((copy / "stats.py").read_text() + "\nfrom .envs import tasks\n")
    assert violations(copy) == [
        "vlashield.stats (ground) imports vlashield.envs.tasks (envs), which is not below it",
        "vlashield.training.planted (training) imports vlashield.risk.model (risk), which is not below it",
    ]


def cycle(root: Path) -> list[str] | None:
    """A cycle of module imports in the package (inside a room too), or None."""
    try:
        TopologicalSorter(imports(root)).prepare()
    except CycleError as err:
        return err.args[1]
    return None


def test_no_module_import_cycle():
    assert cycle(PACKAGE) is None


def test_a_planted_cycle_fails(tmp_path):
    copy = _copy(tmp_path)
    (copy / "risk" / "planted_a.py").write_text("from vlashield.risk import planted_b\n")
    (copy / "risk" / "planted_b.py").write_text("def f():\n    from vlashield.risk.planted_a import g\n")
    assert set(cycle(copy)) == {"vlashield.risk.planted_a", "vlashield.risk.planted_b"}

"""The folder tree is the architecture: each layer imports only the layers below it
(docs/architecture.md). A new import that points upward fails here, naming the file."""

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

# package -> the packages it may import besides itself (transitively below it)
ALLOWED: dict[str, set[str]] = {
    "schemas": set(),
    "twin": {"schemas"},
    "services.core": {"schemas", "twin"},
    "services.bus": {"schemas", "twin", "services.core"},
    "services.log": {"schemas", "twin", "services.core", "services.bus"},
    "services.daemon": {"schemas", "twin", "services.core", "services.bus", "services.log"},
    "services.tools": {"schemas", "twin", "services.core", "services.bus", "services.log",
                       "services.daemon"},
    "services.api": {"schemas", "twin", "services.core", "services.bus", "services.log",
                     "services.daemon", "services.tools"},
    "services.cli": {"schemas", "twin", "services.core", "services.bus", "services.log",
                     "services.daemon", "services.tools", "services.api"},
}


def _layer(module: str) -> str | None:
    for name in sorted(ALLOWED, key=len, reverse=True):
        if module == name or module.startswith(name + "."):
            return name
    return None


def _imports(path: Path) -> set[str]:
    found = set()
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
        if isinstance(node, ast.Import):
            found.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            found.add(node.module)
    return found


def test_every_layer_imports_only_the_layers_below_it() -> None:
    wrong = []
    files = [p for top in ("schemas", "twin", "services") for p in (ROOT / top).rglob("*.py")]
    assert len(files) > 80
    for path in files:
        module = ".".join(path.relative_to(ROOT).with_suffix("").parts)
        if module == "services.__init__":
            continue  # the namespace of the layers, empty
        own = _layer(module)
        assert own is not None, f"{module} lies in no layer: add its package to ALLOWED"
        for imported in _imports(path):
            target = _layer(imported)
            if target is not None and target != own and target not in ALLOWED[own]:
                wrong.append(f"{path.relative_to(ROOT)} ({own}) imports {imported} ({target})")
    assert not wrong, "imports that point upward:\n" + "\n".join(sorted(wrong))


def test_the_rule_catches_an_upward_import(tmp_path: Path) -> None:
    planted = tmp_path / "x.py"
    planted.write_text("from services.daemon.daemon import Daemon\nimport twin.model\n")
    imported = _imports(planted)
    assert "services.daemon" not in ALLOWED["services.core"]
    assert {_layer(m) for m in imported} == {"services.daemon", "twin"}

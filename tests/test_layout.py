"""The package's layout (README, "Layout"; docs/design.md section 2): subpackages by layer, each
importing only the layers before it, no import cycle, and nothing that points outside the repo."""

import ast
import re
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
PACKAGE = ROOT / "python" / "faster"
# In order: a module may import its own layer and the layers before it.
LAYERS = ("core", "policy", "runtime", "serving", "sim", "training", "integrations", "studies", "cli")
# The one import against the order: the simulator writes its demonstrations in the trainer's
# episode format (and the trainer's on-policy aggregation drives the simulator).
EXCEPTIONS = {("faster.sim.rollout", "faster.training.data")}


def _modules() -> dict[str, Path]:
    out = {}
    for path in PACKAGE.rglob("*.py"):
        parts = list(path.relative_to(PACKAGE.parent).with_suffix("").parts)
        if parts[-1] == "__init__":
            parts = parts[:-1]
        out[".".join(parts)] = path
    return out


def _imports(name: str, path: Path, modules) -> set[str]:
    """Every faster module ``name`` imports, at the top or inside a function."""
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    found = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")[: len(package.split(".")) - node.level + 1]
                target = ".".join(base + ([node.module] if node.module else []))
            else:
                target = node.module or ""
            for alias in node.names:
                sub = f"{target}.{alias.name}"
                found.add(sub if sub in modules or alias.name == "_core" else target)
        elif isinstance(node, ast.Import):
            found.update(a.name for a in node.names)
    return {m for m in found if m.startswith("faster") and m != name}


def _layer(name: str) -> str:
    parts = name.split(".")
    if name in ("faster.cli", "faster.__main__"):
        return "cli"
    return parts[1] if len(parts) > 2 or (len(parts) == 2 and parts[1] in LAYERS) else "core"


def test_each_layer_imports_only_the_layers_before_it():
    modules = _modules()
    assert {_layer(m) for m in modules} == set(LAYERS)
    wrong = []
    for name, path in modules.items():
        for target in _imports(name, path, modules):
            if LAYERS.index(_layer(target)) > LAYERS.index(_layer(name)) and (name, target) not in EXCEPTIONS:
                wrong.append(f"{name} -> {target}")
    assert not wrong, wrong


def test_no_module_imports_itself_back():
    modules = _modules()
    graph = {m: {t for t in _imports(m, p, modules) if t in modules} for m, p in modules.items()}
    state: dict[str, int] = {}

    def visit(m: str, path: list[str]) -> None:
        state[m] = 1
        for t in graph[m]:
            assert state.get(t) != 1, " -> ".join(path[path.index(t) :] + [m, t]) if t in path else (m, t)
            if not state.get(t):
                visit(t, path + [m])
        state[m] = 2

    for m in graph:
        if not state.get(m):
            visit(m, [])


def test_the_server_does_not_import_the_robot_client():
    modules = _modules()
    assert "faster.runtime.client" not in _imports("faster.serving.server", modules["faster.serving.server"], modules)


def test_the_robot_side_and_the_command_line_import_no_torch():
    code = (
        "import sys, faster, faster.cli, faster.policy, faster.policy.config, faster.runtime.client, "
        "faster.runtime.plan, faster.runtime.wall_clock, faster.runtime.virtual_clock\n"
        "faster.cli.build_parser()\n"
        "assert 'torch' not in sys.modules, sorted(m for m in sys.modules if m.startswith('faster'))"
    )
    subprocess.run([sys.executable, "-c", code], check=True, cwd=ROOT)


def test_every_public_name_still_imports_from_faster():
    import faster

    for name in faster.__all__:
        assert getattr(faster, name) is not None, name


def _text_files():
    tracked = subprocess.run(
        ["git", "ls-files", "--cached", "--others", "--exclude-standard"], cwd=ROOT, capture_output=True, text=True
    ).stdout.split()
    for rel in tracked:
        path = ROOT / rel
        if (
            path.suffix in (".py", ".md", ".rs", ".pyi", ".toml", ".txt")
            and path.is_file()
            and path != Path(__file__).resolve()
        ):
            yield rel, path.read_text(errors="replace")


def test_nothing_points_outside_the_repo():
    outside = re.compile("DESIGN" + r"\.md|" + "faster-" + "paper|shared/" + "paper")
    found = [
        f"{rel}:{n}"
        for rel, text in _text_files()
        for n, line in enumerate(text.splitlines(), 1)
        if outside.search(line)
    ]
    assert not found, found


def test_the_cited_design_sections_exist():
    design = (ROOT / "docs" / "design.md").read_text()
    sections = set(re.findall(r"^## (\d+)\. ", design, re.M))
    cited = {(rel, n) for rel, text in _text_files() for n in re.findall(r"design\.md[^\n]{0,40}?section (\d+)", text)}
    assert cited, "no citation of docs/design.md found"
    assert all(n in sections for _, n in cited), sorted(c for c in cited if c[1] not in sections)

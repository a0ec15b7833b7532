"""The package's import graph (every import, those inside functions too): no loop, and the rooms
the issue tracker asked to keep low stay low. Reads the sources with `ast`; imports nothing."""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _module_name(path: Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


MODULES = {_module_name(p): p for p in sorted((ROOT / "mjx_reach").rglob("*.py"))}


def imports(path: Path) -> set[str]:
    """The project modules `path` imports (a `from package import name` counts the submodule)."""
    found = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.module and not node.level:
            names = [node.module] + [f"{node.module}.{a.name}" for a in node.names]
        else:
            continue
        for name in names:
            while name and name not in MODULES:
                name = name.rpartition(".")[0]
            if name:
                found.add(name)
    me = _module_name(path) if path.is_relative_to(ROOT / "mjx_reach") else ""
    # A submodule's own packages are loaded with it, not imported by it.
    return {m for m in found if m != me and not me.startswith(m + ".")}


GRAPH = {name: imports(path) for name, path in MODULES.items()}


def test_no_import_loop():
    done: set[str] = set()

    def visit(name: str, path: tuple[str, ...]) -> None:
        assert name not in path, " -> ".join((*path, name))
        if name in done:
            return
        for target in GRAPH[name]:
            visit(target, (*path, name))
        done.add(name)

    for name in GRAPH:
        visit(name, ())


def test_the_env_loop_imports_only_the_detectors_config_boxes_and_model():
    detector = {m for m in GRAPH["mjx_reach.detector_obs"] if m.startswith("mjx_reach.detector.")}
    allowed = {f"mjx_reach.detector.{m}" for m in ("config", "boxes", "model")}
    assert detector <= allowed


def test_low_rooms_stay_below_training():
    for low in (
        "checkpoint", "checkpoint_checks", "run_dir", "sharding", "render", "render_pallas",
        "render_hits", "randomize", "env", "vec_env",
    ):  # fmt: skip
        assert "mjx_reach.training" not in GRAPH[f"mjx_reach.{low}"], low
    assert "mjx_reach.renderers" not in GRAPH["mjx_reach.render_pallas"]
    assert "mjx_reach.render_pallas" not in GRAPH["mjx_reach.render"]
    assert GRAPH["mjx_reach.randomize"] == {"mjx_reach.render"}  # below the env, beside the casters
    assert GRAPH["mjx_reach.render_hits"] == set()  # the hit tests: the casters' shared floor


def test_train_py_is_a_shell_over_the_clis_rooms():
    """train.py imports the command line's rooms and the host loop's tools, nothing deeper; no
    library module imports those rooms but each other."""
    shell_rooms = {f"mjx_reach.{m}" for m in ("cli", "launch", "commands")}
    tools = {f"mjx_reach.{m}" for m in ("checkpoint", "logs", "compilation")}
    assert imports(ROOT / "train.py") - {"mjx_reach"} <= shell_rooms | tools
    for name, targets in GRAPH.items():
        if name not in shell_rooms:
            assert not targets & shell_rooms, name

"""The folder tree is the architecture: packages stack in floors that import only downward,
with no circle anywhere in the import graph, and only oebevseg_ros/ imports rclpy."""

import ast
import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
FLOORS = {"oebevseg_core": 1, "msg_adapters": 2, "live_runtime": 3, "bags": 4,
          "oebevseg_ros": 5}
ROS_AND_BAG_LIBS = ("rclpy", "rosbags", "mcap", "mcap_ros2", "rosidl_runtime_py")


def module_name(path: Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def imports_of(path: Path, modules: frozenset = frozenset()) -> set[str]:
    """Every module ``path`` imports, at any depth (a function's lazy import counts too);
    ``from package import module`` (one of ``modules``) depends on that module only."""
    name, out = module_name(path), set()
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            out |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                base = ".".join(package.split(".")[:len(package.split(".")) - node.level + 1]
                                + ([base] if base else []))
            subs = {f"{base}.{a.name}" for a in node.names}
            out |= subs & modules
            if subs - modules:
                out.add(base)
    return out


def graph() -> dict[str, set[str]]:
    files = [p for pkg in FLOORS for p in (ROOT / pkg).rglob("*.py")]
    mods = {module_name(p): p for p in files}
    names = frozenset(mods)
    return {m: {i for i in imports_of(p, names) if i in mods and i != m}
            for m, p in mods.items()}


def test_every_import_points_down_a_floor_or_stays_on_its_own():
    bad = [f"{m} -> {i}" for m, deps in graph().items() for i in deps
           if FLOORS[i.split(".")[0]] > FLOORS[m.split(".")[0]]]
    assert bad == [], "imports from a higher floor:\n" + "\n".join(bad)


# Inside oebevseg_core the same rule, one level down: its subpackages on floors, with its
# top-level modules (the grid, geometry, types and other contracts every layer shares) as one
# unit under them; the preprocessing step is a top-level module above the models (it reads
# a ModelConfig) and below the dataset that calls it.
CORE_FLOORS = {"util": 0, "contracts": 1, "ops": 2, "models": 3, "preprocess": 4, "data": 5,
               "synth": 6, "engine": 6, "deploy": 7}


def core_unit(module: str) -> str:
    parts = module.split(".")
    if len(parts) == 1:
        return "contracts"  # the package's own __init__
    if (ROOT / "oebevseg_core" / parts[1]).is_dir():
        return parts[1]
    return "preprocess" if parts[1] == "preprocess" else "contracts"


def test_inside_the_core_every_import_points_down_a_floor_or_stays_in_its_unit():
    """Lazy imports (inside functions) included: a loop through one is a loop all the same."""
    units = {core_unit(m) for m in graph() if m.split(".")[0] == "oebevseg_core"}
    assert units == set(CORE_FLOORS), units
    bad = [f"{m} -> {i}" for m, deps in graph().items() if m.split(".")[0] == "oebevseg_core"
           for i in deps if i.split(".")[0] == "oebevseg_core"
           and core_unit(i) != core_unit(m)
           and CORE_FLOORS[core_unit(i)] >= CORE_FLOORS[core_unit(m)]]
    assert bad == [], "imports from a floor not below:\n" + "\n".join(bad)


def test_the_import_graph_has_no_circle():
    g = graph()
    # A package's __init__ and the modules it re-exports are one node in Python's eyes only
    # when the module imports its own package back: that is a circle too.
    state: dict[str, int] = {}
    cycles = []

    def visit(m, path):
        state[m] = 1
        for d in sorted(g[m]):
            if state.get(d) == 1:
                cycles.append(" -> ".join(path[path.index(d):] + [d]))
            elif d not in state:
                visit(d, path + [d])
        state[m] = 2

    for m in sorted(g):
        if m not in state:
            visit(m, [m])
    assert cycles == [], "import circles:\n" + "\n".join(cycles)


def test_only_oebevseg_ros_imports_rclpy_and_the_lower_floors_no_bag_library():
    offenders = []
    for p in ROOT.rglob("*.py"):
        rel = p.relative_to(ROOT)
        if rel.parts[0] in (".venv", "build", "install", "log"):
            continue
        roots = {i.split(".")[0] for i in imports_of(p)}
        if "rclpy" in roots and rel.parts[0] not in ("oebevseg_ros", "tests", "launch"):
            offenders.append(f"{rel}: rclpy")
        if rel.parts[0] in ("oebevseg_core", "msg_adapters", "live_runtime"):
            offenders += [f"{rel}: {r}" for r in roots & set(ROS_AND_BAG_LIBS)]
    assert offenders == []


def test_bench_imports_no_tests_and_edits_no_sys_path():
    for p in (ROOT / "bench").glob("*.py"):
        text = p.read_text()
        assert "sys.path" not in text, p.name
        assert not any(i.split(".")[0] == "tests" for i in imports_of(p)), p.name


def test_no_test_module_imports_another():
    """Shared test code lives in tests/helpers/ (or a conftest), so that a test module is run,
    not imported: one that imports another runs the other's fixtures' imports and hides what
    each needs."""
    files = list((ROOT / "tests").rglob("*.py"))
    names = frozenset(module_name(p) for p in files)
    test_modules = {module_name(p) for p in files if p.name.startswith("test_")}
    found = {module_name(p): sorted(imports_of(p, names) & test_modules - {module_name(p)})
             for p in files}
    assert {m: i for m, i in found.items() if i} == {}


CODE = """
import json, sys
import oebevseg_core, oebevseg_core.data, oebevseg_core.synth.generate, oebevseg_core.viz
import oebevseg_core.data.check, oebevseg_core.models, oebevseg_core.ops
import oebevseg_core.preprocess, oebevseg_core.engine.checkpoint, oebevseg_core.models.summary
import oebevseg_core.engine.trainer, oebevseg_core.rig_yaml
import msg_adapters.image, msg_adapters.camera_info, msg_adapters.pointcloud2
import msg_adapters.grid, msg_adapters.common
import live_runtime.loop, live_runtime.pipeline, live_runtime.runner
import live_runtime.model_process
bad = sorted(m for m in sys.modules
             if m.split('.')[0] in ('rclpy', 'rosbags', 'mcap', 'mcap_ros2')
             or m.split('.')[0].endswith('_msgs'))
print(json.dumps(bad))
"""


def test_the_lower_floors_load_no_ros_or_bag_module():
    out = subprocess.run([sys.executable, "-c", CODE], check=True, capture_output=True,
                         text=True).stdout
    loaded = json.loads(out.strip().splitlines()[-1])
    assert loaded == [], f"ROS/bag modules loaded by the lower floors: {loaded}"


TORCH_FREE = """
import sys
from oebevseg_ros.cli import build_parser
build_parser()
import bags.convert, oebevseg_ros.replay, oebevseg_ros.record, oebevseg_ros.bev_node
import oebevseg_core.data.targets, oebevseg_core.models.config, oebevseg_core.preprocess
print('torch' in sys.modules)
"""


def test_the_parser_and_the_commands_that_move_bags_do_not_load_pytorch():
    """`oebevseg --help`, replay, record, convert, and bev_node's parameter checks start in a
    fraction of a second; PyTorch loads with the model only."""
    out = subprocess.run([sys.executable, "-c", TORCH_FREE], check=True, capture_output=True,
                         text=True).stdout
    assert out.strip().splitlines()[-1] == "False"
    import oebevseg_core.data
    import oebevseg_core.models

    assert oebevseg_core.models.OEBevSeg.__name__ == "OEBevSeg"  # still there, on first use
    assert oebevseg_core.data.NuScenesBevDataset.__name__ == "NuScenesBevDataset"
    with pytest.raises(AttributeError, match="no attribute 'Nothing'"):
        oebevseg_core.models.Nothing  # noqa: B018


def test_the_long_modules_a_parallel_run_starts_first_exist():
    from tests.conftest import LONG_MODULES

    missing = [m for m in LONG_MODULES if not (ROOT / m).is_file()]
    assert not missing, f"tests/conftest.py LONG_MODULES names no such module: {missing}"

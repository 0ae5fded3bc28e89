"""Dependencies point down (README, "Layout"): checked on the source, so a test can fail."""

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ["bidex_common", "bidex_refine", "bidex_sim_bridge", "bidex_perception",
            "bidex_arm_ik", "bidex_affordance", "bidex_baselines", "bidex"]  # fmt: skip
# ROS node adapters: ``node.py``, or ``<name>_node.py`` where a package runs several nodes
# (bidex_arm_ik: ik_filter, executor). They may import anything, ROS included.
NODE_SUFFIX = "_node.py"
# The ROS message conversions and the node life cycle the node adapters share (one copy
# instead of one per node). They import ROS, so they are exempt from the ROS-free rule; in
# exchange no library module may import them (see test_ros_adapters_are_imported_only_by_nodes).
ROS_ADAPTERS = {"bidex_common/ros_msgs.py", "bidex_common/ros_node.py"}
ROS_MODULES = {"rclpy", "rosidl_runtime_py", "builtin_interfaces", "std_msgs", "sensor_msgs",
               "geometry_msgs", "trajectory_msgs", "rcl_interfaces", "std_srvs",
               "bidex_interfaces"}  # fmt: skip
# what each library may import from the project (node adapters are exempt)
ALLOWED = {
    "bidex_common": set(),
    "bidex_refine": {"bidex_common"},
    "bidex_sim_bridge": {"bidex_common"},
    "bidex_perception": {"bidex_common"},
    "bidex_arm_ik": {"bidex_common"},
    "bidex_affordance": {"bidex_common", "bidex_refine", "bidex_sim_bridge"},
    # baselines with machinery of their own (DDPM+Opt) reuse the affordance package's
    # checkpoint and sampling helpers; nothing below imports them
    "bidex_baselines": {"bidex_common", "bidex_affordance"},
    "bidex": set(PACKAGES),
}


def _modules(path: Path) -> set[str]:
    """Every module ``path`` imports, dotted (``a.b`` for ``from a.b import c``)."""
    tree = ast.parse(path.read_text())
    names = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names.add(node.module)
            names |= {f"{node.module}.{a.name}" for a in node.names}
    return names


def _imports(path: Path) -> set[str]:
    return {m.split(".")[0] for m in _modules(path)}


def _is_node(path: Path) -> bool:
    return path.name == "node.py" or path.name.endswith(NODE_SUFFIX)


@pytest.mark.parametrize("package", PACKAGES)
def test_package_imports_only_what_it_stands_on(package):
    for path in (ROOT / package).rglob("*.py"):
        if _is_node(path):
            continue
        rel = path.relative_to(ROOT).as_posix()
        project = {n for n in _imports(path) if n in PACKAGES} - {package}
        assert project <= ALLOWED[package], f"{rel} imports {project}"
        if package == "bidex" or rel in ROS_ADAPTERS:
            continue
        assert not (ROS_MODULES & _imports(path)), (
            f"{rel}: library code must be ROS-free (use a node adapter)"
        )


def test_ros_adapters_are_imported_only_by_nodes():
    adapters = {a.removesuffix(".py").replace("/", ".") for a in ROS_ADAPTERS}
    for package in PACKAGES:
        for path in (ROOT / package).rglob("*.py"):
            if _is_node(path) or package == "bidex":
                continue
            used = _modules(path) & adapters
            assert not used, f"{path.relative_to(ROOT)} imports {used}: node adapters only"


LOG_METHODS = {"debug", "info", "warn", "warning", "error", "fatal"}


def _severity_chosen_at_run_time(call: ast.Call) -> bool:
    """``(log.info if c else log.warning)(...)`` or ``getattr(log, level)(...)``: one call site
    whose severity changes between calls."""
    func = call.func
    if isinstance(func, ast.IfExp):
        branches = (func.body, func.orelse)
        return any(isinstance(b, ast.Attribute) and b.attr in LOG_METHODS for b in branches)
    return (isinstance(func, ast.Call) and isinstance(func.func, ast.Name)
            and func.func.id == "getattr" and len(func.args) >= 2
            and not isinstance(func.args[1], ast.Constant))  # fmt: skip


def test_no_logging_call_site_changes_severity():
    # rclpy remembers each call site's severity and raises ValueError when the same site logs
    # at another one: in a node that kills the process (a perception node died this way when
    # a "waiting" info line and a "no object" warning shared one line).
    for package in PACKAGES:
        for path in (ROOT / package).rglob("*.py"):
            tree = ast.parse(path.read_text())
            bad = [n.lineno for n in ast.walk(tree)
                   if isinstance(n, ast.Call) and _severity_chosen_at_run_time(n)]  # fmt: skip
            assert not bad, f"{path.relative_to(ROOT)}:{bad}: one logging call per severity"


def test_severity_check_catches_the_pattern():
    bad = ast.parse("(log.info if waiting else log.warning)('x')").body[0].value
    good = ast.parse("log.warning('x')").body[0].value
    assert _severity_chosen_at_run_time(bad) and not _severity_chosen_at_run_time(good)


def test_no_module_imports_the_cli_back():
    """bidex/cli.py is the entry point: subcommand modules take shared helpers (provenance,
    asset loading) from their own modules, so there is no import circle in bidex/."""
    offenders = [str(p.relative_to(ROOT)) for p in sorted((ROOT / "bidex").glob("*.py"))
                 if p.name not in ("cli.py", "__main__.py") and "bidex.cli" in _modules(p)]
    assert offenders == []

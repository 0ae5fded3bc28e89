"""Dependencies point down (DESIGN.md section 2): checked on the source, so a test can fail."""

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ["bidex_common", "bidex_refine", "bidex_sim_bridge", "bidex_perception",
            "bidex_arm_ik", "bidex_affordance", "bidex"]  # fmt: skip
# what each library may import from the project (node.py adapters are exempt)
ALLOWED = {
    "bidex_common": set(),
    "bidex_refine": {"bidex_common"},
    "bidex_sim_bridge": {"bidex_common"},
    "bidex_perception": {"bidex_common"},
    "bidex_arm_ik": {"bidex_common"},
    "bidex_affordance": {"bidex_common", "bidex_refine", "bidex_sim_bridge"},
    "bidex": set(PACKAGES),
}


def _imports(path: Path) -> set[str]:
    tree = ast.parse(path.read_text())
    names = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names |= {a.name.split(".")[0] for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names.add(node.module.split(".")[0])
    return names


@pytest.mark.parametrize("package", PACKAGES)
def test_package_imports_only_what_it_stands_on(package):
    for path in (ROOT / package).rglob("*.py"):
        if path.name == "node.py":
            continue
        project = {n for n in _imports(path) if n in PACKAGES} - {package}
        assert project <= ALLOWED[package], f"{path.relative_to(ROOT)} imports {project}"
        assert not ({"rclpy", "rosidl_runtime_py"} & _imports(path)) or package == "bidex", (
            f"{path.relative_to(ROOT)}: library code must be ROS-free (use node.py)"
        )

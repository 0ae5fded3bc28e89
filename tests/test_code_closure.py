"""bidex.code_closure: the project files a module depends on, by reading imports."""

from bidex.code_closure import imported_files


def _tree(tmp_path):
    files = {
        "pkg/__init__.py": "",
        "pkg/a.py": "import numpy\n\ndef f():\n    from pkg.b import g  # a lazy import counts\n",
        "pkg/b.py": "from . import c\nfrom .sub import d\n",
        "pkg/c.py": "",
        "pkg/sub/__init__.py": "",
        "pkg/sub/d.py": "from ..c import X\n",
        "pkg/unused.py": "import pkg.a\n",
        "other/__init__.py": "",
        "other/e.py": "",
    }
    for name, text in files.items():
        path = tmp_path / name
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(text)


def test_follows_lazy_relative_and_package_imports_only_inside_the_project(tmp_path):
    _tree(tmp_path)
    got = imported_files(["pkg/a.py"], tmp_path)
    assert got == ("pkg/__init__.py", "pkg/a.py", "pkg/b.py", "pkg/c.py",
                   "pkg/sub/__init__.py", "pkg/sub/d.py")  # fmt: skip
    assert imported_files(["pkg/c.py"], tmp_path) == ("pkg/c.py",)


def test_the_evaluation_depends_on_the_code_that_shapes_a_record():
    got = set(imported_files(["bidex_affordance/evaluation.py", "bidex_baselines/ddpm.py"]))
    for part in ("bidex_refine/energy.py", "bidex_refine/optimizer.py",
                 "bidex_refine/self_collision.py", "bidex_refine/initializations.py",
                 "bidex_sim_bridge/validator.py", "bidex_common/hand_kinematics.py",
                 "bidex_common/objects/library.py", "bidex_baselines/ddpm.py"):  # fmt: skip
        assert part in got, part
    assert not any(f.endswith("node.py") for f in got)  # no ROS adapter shapes a record

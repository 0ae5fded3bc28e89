"""The README and docs/: their Python examples run, their links resolve, the README stays short."""

import re
import subprocess
import sys

import pytest

from bidex.paths import ROOT

PAGES = [ROOT / "README.md", ROOT / "CHANGELOG.md", *sorted((ROOT / "docs").glob("*.md"))]
FENCE = re.compile(r"^```python\n(.*?)^```", re.M | re.S)


def _examples() -> list[tuple[str, int, str]]:
    found = []
    for page in PAGES:
        for k, match in enumerate(FENCE.finditer(page.read_text())):
            found.append((page.relative_to(ROOT).as_posix(), k, match.group(1)))
    return found


EXAMPLES = _examples()


def test_the_readme_and_docs_have_examples():
    pages = {page for page, _, _ in EXAMPLES}
    assert "README.md" in pages and len(pages) >= 3


@pytest.mark.parametrize("page, index, code", EXAMPLES,
                         ids=[f"{p}#{k}" for p, k, _ in EXAMPLES])  # fmt: skip
def test_python_example_runs(page, index, code):
    """Each example in a fresh interpreter from the repository root, as a reader pastes it."""
    done = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True,
                          text=True, timeout=300)  # fmt: skip
    assert done.returncode == 0, f"{page} example {index} failed:\n{done.stderr[-3000:]}"


def test_relative_links_resolve():
    for page in PAGES:
        for target in re.findall(r"\]\(([^)#\s]+)(?:#[^)]*)?\)", page.read_text()):
            if re.match(r"[a-z]+://", target):
                continue
            assert (page.parent / target).exists(), f"{page.name} links {target}, which is missing"


def test_the_readme_is_a_newcomers_page():
    readme = (ROOT / "README.md").read_text()
    assert len(readme.encode()) <= 12 * 1024
    for needed in ("make demo", "make test", "cmake", "libusb", "EGL", "shared memory",
                   "docs/results.md", "Licence"):  # fmt: skip
        assert needed.lower() in readme.lower(), needed

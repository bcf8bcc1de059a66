"""The README keeps exactly two set-up commands, and CI runs the test one."""

from __future__ import annotations

import pathlib
import re

ROOT = pathlib.Path(__file__).resolve().parents[1]


def _block_after(text: str, marker: str) -> str:
    m = re.search(re.escape(marker) + r"\s*```bash\n(.*?)\n```", text, re.S)
    assert m, f"no bash block after {marker}"
    return m.group(1).strip()


def test_readme_has_the_two_setup_commands():
    text = (ROOT / "README.md").read_text()
    main = _block_after(text, "<!-- main-command -->")
    tests = _block_after(text, "<!-- test-command -->")
    assert text.count("```bash") == 2
    for cmd in (main, tests):
        assert cmd.startswith("python3 -m venv .venv && .venv/bin/pip install -e ")
    module = re.search(r"-m (experiments\.\w+)", main).group(1)
    assert (ROOT / (module.replace(".", "/") + ".py")).is_file()
    assert "pytest" in tests
    assert "test-command" in (ROOT / ".ci" / "run").read_text()

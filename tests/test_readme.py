"""Every ```python block of README.md runs as written (copy-paste safe)."""

import importlib.util
import re
from pathlib import Path

import pytest

README = Path(__file__).resolve().parents[1] / "README.md"
BLOCKS = re.findall(r"^```python\n(.*?)^```", README.read_text(), flags=re.S | re.M)

# third-party packages a block may need that the test environment may lack (the block is skipped, not faked)
OPTIONAL = ("safety_gymnasium",)


def test_readme_has_python_blocks():
    assert len(BLOCKS) >= 2


@pytest.mark.parametrize("index", range(len(BLOCKS)))
def test_readme_block_runs(index):
    code = BLOCKS[index]
    for module in OPTIONAL:
        if f"# needs {module}" in code and importlib.util.find_spec(module) is None:
            pytest.skip(f"README block {index} needs {module}, which is not installed here")
    exec(compile(code, f"README.md python block {index}", "exec"), {"__name__": "readme"})

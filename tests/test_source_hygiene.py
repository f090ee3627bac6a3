"""Every Python source compiles without warnings: an invalid escape such as ``"\\d"`` in a docstring (LaTeX in a
non-raw string) is a SyntaxWarning today and an error in a later Python."""

import warnings
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def test_every_source_compiles_without_warnings():
    sources = sorted(p for d in ("torchrl_safe", "recipes", "benchmarks", "tests", "examples")
                     for p in (REPO / d).rglob("*.py"))
    assert len(sources) > 50
    bad = []
    for path in sources:
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            compile(path.read_text(), str(path), "exec")
        bad += [f"{path.relative_to(REPO)}:{w.lineno}: {w.message}" for w in caught]
    assert not bad, "\n".join(bad)

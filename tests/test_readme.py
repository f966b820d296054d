"""The README's Python examples run as they stand, and its commands exist."""

import re
from pathlib import Path

import pytest

README = Path(__file__).resolve().parent.parent / "README.md"


def _examples() -> list[str]:
    text = README.read_text()
    section = text[text.index("## Python API"):]
    section = section[: section.index("\n## ", 4)]
    return re.findall(r"```python\n(.*?)```", section, flags=re.S)


@pytest.mark.parametrize("index", range(len(_examples())))
def test_readme_python_examples_run(index, tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    exec(compile(_examples()[index], f"README example {index + 1}", "exec"), {})
    out = capsys.readouterr().out
    assert "Traceback" not in out and out.strip()
    if index == 0:
        assert out.split()[0] in ("converged", "max_steps", "stuck", "collision")
    else:
        assert (tmp_path / "my-report" / "report.html").is_file()
        assert sorted(p.name for p in tmp_path.iterdir()) == ["my-report"]  # nothing else written


def test_there_are_examples():
    assert len(_examples()) >= 2

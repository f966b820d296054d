"""A stand-in for acados' ``t_renderer`` (github acados/tera_renderer), on PyPI's ``pytera``.

acados_template renders its C templates by running ``t_renderer GLOB TEMPLATE JSON OUT``
(render TEMPLATE, found among the templates GLOB matches, with the JSON file as context,
into OUT) and checks ``t_renderer --version``; it downloads the binary from GitHub on first
use, which a machine without internet cannot. ``pytera`` wraps the same engine (Rust's tera).

``python tools/t_renderer.py --install PATH`` writes an executable PATH that runs this file
with the current interpreter (``make acados`` puts it at ``$ACADOS_SOURCE_DIR/bin/t_renderer``).
"""

from __future__ import annotations

import json
import os
import sys
from pathlib import Path

VERSION = "0.2.1"  # what acados 21376cb asks for


def render(glob: str, template: str, context: str, out: str) -> None:
    """Render ``template`` with the JSON ``context`` into ``out``."""
    from pytera import PyTera

    data = json.loads(Path(context).read_text())
    Path(out).write_text(PyTera(glob).render_template(template, **data))


def install(path: Path) -> None:
    """Write an executable ``path`` that runs this renderer with this interpreter."""
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(f"#!{sys.executable}\nimport runpy, sys\nsys.argv[0] = {str(path)!r}\n"
                    f"runpy.run_path({str(Path(__file__).resolve())!r}, run_name='__main__')\n")
    os.chmod(path, 0o755)


def main(argv: list[str]) -> int:
    """The command line acados uses."""
    if argv == ["--version"]:
        print(f"t_renderer {VERSION}")
        return 0
    if len(argv) == 2 and argv[0] == "--install":
        install(Path(argv[1]))
        return 0
    if len(argv) != 4:
        print("usage: t_renderer TEMPLATE_GLOB TEMPLATE_FILE JSON_FILE OUT_FILE", file=sys.stderr)
        return 2
    try:
        render(*argv)
    except Exception as exc:  # acados reads a non-zero exit as a failed render
        print(f"t_renderer: {type(exc).__name__}: {exc}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))

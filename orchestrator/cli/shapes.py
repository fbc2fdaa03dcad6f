"""`amorph shapes`: the built-in shapes, or one drawn with its module ids."""
from __future__ import annotations

from typing import Annotated, Optional

import typer

from module_node.shapes import TURN_ARROWS, builtin_catalogue, resolve_shape
from orchestrator.cli.common import config_errors, say
from orchestrator.output import modules
from orchestrator.config import shape_of


def shapes(
    name: Annotated[Optional[str], typer.Argument(help="A shape to draw (built-in or file).")] = None,
):
    """List the built-in shapes, or draw one with its module ids (and, if any module is
    turned, each module's own north)."""
    if name is None:
        for key, desc in builtin_catalogue():
            if "-" in key and key[-1].isupper() or "[" in key or "+" in key:
                say.print(f"  {key:<18} {desc}")
                continue
            s = resolve_shape(key)
            say.print(f"  {key:<18} {desc} ({modules(s.n)}, diameter {s.diameter})")
        say.print("Draw one with `amorph shapes NAME`; a shape file is a text grid: '#' a module, '.' empty "
                  "('>', 'v', '<': a module turned a quarter, a half, three quarters clockwise).")
        return
    with config_errors():
        s = shape_of(name, option="amorph shapes")
    own = f"; each module's own north: {' '.join(TURN_ARROWS)}" if s.turned else ""
    say.print(f"{s.name}: {modules(s.n)}, diameter {s.diameter}, max degree {s.max_degree} (north up{own})")
    index = {rc: i for i, rc in enumerate(s.cells)}
    rows = max(r for r, _ in s.cells) + 1
    cols = max(c for _, c in s.cells) + 1
    width = len(str(s.n - 1)) + 1
    arrows = [TURN_ARROWS[t] for t in s.turn.tolist()] if s.turned else None
    for r in range(rows):
        if arrows is None:
            say.print("".join((f"{index[(r, c)]:>{width}}" if (r, c) in index else " " * (width - 1) + ".")
                              for c in range(cols)))
        else:  # each id with its arrow after it
            say.print("".join((f"{index[(r, c)]:>{width}}{arrows[index[(r, c)]]}" if (r, c) in index
                               else " " * (width - 1) + ". ") for c in range(cols)).rstrip())

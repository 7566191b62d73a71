"""Dispatch for `python -m PACKAGE COMMAND ...`, shared by both packages."""

from __future__ import annotations

import importlib
import sys
from collections.abc import Mapping, Sequence


def dispatch(prog: str, commands: Mapping[str, tuple[str, str]],
             argv: Sequence[str] | None = None) -> int:
  """Runs `commands[argv[0]]`: a (module, description) pair; the module's
  `main(argv)` gets the remaining arguments. No command or --help lists them."""
  argv = list(sys.argv[1:] if argv is None else argv)
  width = max(10, *map(len, commands))
  usage = "\n".join(
      [f"usage: {prog} COMMAND [ARGS]", "", "commands:"]
      + [f"  {name:{width}s} {desc}" for name, (_, desc) in commands.items()]
      + ["", f"`{prog} COMMAND --help` describes each one."])
  if not argv or argv[0] in ("-h", "--help"):
    print(usage)
    return 0
  if argv[0] not in commands:
    print(f"{prog}: unknown command {argv[0]!r}\n\n{usage}", file=sys.stderr)
    return 2
  module = importlib.import_module(commands[argv[0]][0])
  return module.main(argv[1:])

"""Command line: ``rfjax paper | sweep | worst-case | verdict`` (also ``python -m rfjax``).

Each command lives in a module of :mod:`rfjax.experiments` that provides
``configure(parser)`` (declares its options) and ``run(args) -> int``. A bad option is
reported before any work starts, with exit code 2.
"""

from __future__ import annotations

import argparse
import importlib
import sys

from ._host import configure_host
from .experiments._options import UsageError as UsageError

COMMANDS = {
    "paper": ("rfjax.experiments.paper_formation", "the paper's formation experiment: learn, fly, plot, summarise"),
    "sweep": ("rfjax.experiments.gamma_study", "Monte Carlo study of the discount bound over random formations"),
    "worst-case": ("rfjax.experiments.worst_case", "gradient search for the worst-case critical discount"),
    "verdict": ("rfjax.experiments.verdict_study", "how far the learner's verdict holds on random plants, windows, noise"),
}


def _parser(argv: list[str]) -> argparse.ArgumentParser:
    """The parser; only the chosen command's module is imported (and configures its options)."""
    parser = argparse.ArgumentParser(prog="rfjax", description=__doc__.splitlines()[0])
    commands = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    chosen = next((arg for arg in argv if not arg.startswith("-")), None)
    for name, (module_name, help_text) in COMMANDS.items():
        sub = commands.add_parser(name, help=help_text, formatter_class=argparse.RawDescriptionHelpFormatter)
        if name == chosen:
            module = importlib.import_module(module_name)
            sub.description = module.__doc__
            module.configure(sub)
            sub.set_defaults(run=module.run)
    return parser


def main(argv=None) -> int:
    """Run a command. ``argv=None`` (the ``rfjax`` program) reads ``sys.argv`` and lets the
    command act on its own process (``rfjax sweep`` restarts itself when stalled); with an
    explicit ``argv`` (a call from Python) a command never replaces or ends the caller."""
    own_process = argv is None
    argv = sys.argv[1:] if own_process else list(argv)
    args = _parser(argv).parse_args(argv)
    args.own_process = own_process
    configure_host()
    import jax

    jax.config.update("jax_enable_x64", True)
    try:
        return int(args.run(args) or 0)
    except UsageError as err:
        print(f"rfjax {args.command}: error: {err}", file=sys.stderr)
        return 2


def run_as_script(command: str) -> None:
    """``rfjax COMMAND`` from a script of the repository's ``experiments/`` (its arguments follow)."""
    sys.argv.insert(1, command)  # main() then reads sys.argv: the command owns this process, as the program's
    sys.exit(main())


if __name__ == "__main__":
    sys.exit(main())

"""The sweep command as the sweep's tests call it: in this process, only the sweep's module loaded; and
a sweep process that a test kills with a chunk written and the next one in flight."""

import os
import threading
from pathlib import Path

import rfjax.cli as cli
from rfjax.sweep import driver

ROOT = Path(__file__).resolve().parents[1]
# A child process's PYTHONPATH: the repository, and this folder (PAUSED_RUNNER imports sweep_cli, test_host its own module).
CHILD_PYTHONPATH = os.pathsep.join(map(str, (ROOT, ROOT / "tests")))
# ``python -c`` code for a child process: ``rfjax sweep ARGS`` with only the sweep's module loaded; and
# the same stopping before it writes its second chunk file, until it is killed.
RUNNER = "import sys, rfjax.cli as c; c.COMMANDS = {'sweep': c.COMMANDS['sweep']}; sys.exit(c.main(sys.argv[1:]))"
PAUSED_RUNNER = "import sweep_cli; sweep_cli.pause_before_second_chunk(); " + RUNNER


def main(monkeypatch, *args) -> int:
    """``rfjax sweep ARGS`` in this process; its exit status (the sibling commands' modules are not needed)."""
    monkeypatch.setattr(cli, "COMMANDS", {"sweep": cli.COMMANDS["sweep"]})
    return cli.main(["sweep", *map(str, args)])


def pause_before_second_chunk() -> None:
    """Make this process's sweep wait for ever before it writes its second chunk file: a SIGKILL then
    lands with one chunk written and the next one in flight, however fast the chunks are computed
    (the optimised build computes the small sweeps' chunks in milliseconds, faster than a test polls)."""
    write, written = driver._write_chunk, []

    def write_then_wait(*args, **kwargs):
        if written:
            threading.Event().wait()
        written.append(True)
        return write(*args, **kwargs)

    driver._write_chunk = write_then_wait

"""The sweep command as the sweep's tests call it: in this process, only the sweep's module loaded; and
a sweep process that a test kills with a chunk written and the next one in flight."""

import threading

import rfjax.cli as cli
from rfjax.sweep import driver

# ``python -c`` code for a child process: ``rfjax sweep ARGS`` that stops before writing its second
# chunk file, until it is killed (the child needs this folder on its PYTHONPATH).
PAUSED_RUNNER = (
    "import sys, sweep_cli, rfjax.cli as c; sweep_cli.pause_before_second_chunk(); "
    "c.COMMANDS = {'sweep': c.COMMANDS['sweep']}; sys.exit(c.main(sys.argv[1:]))"
)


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
